"""The PyBullet simulator: the robot body, its IR sensors, and the ``sim`` node kind.

Importing this package imports no PyBullet. The robot and world descriptions it
simulates are shared data, in :mod:`irmap.framework.mapping`.
"""
