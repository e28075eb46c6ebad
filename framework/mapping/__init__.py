"""The shared mapping core: pure code that the simulator, every node kind and the offline tools import.

Robot descriptions (:mod:`.robot`), worlds and their ground truth (:mod:`.world`,
:mod:`.geometry`), the IR range model of the classic inverse sensor model
(:mod:`.range_model`), and occupancy arithmetic and map files (:mod:`.occupancy`).
Nothing here opens a bus, starts a process, or imports PyBullet, torch or scikit-learn.
"""
