"""The benchmarks of ``irmap bench NAME`` (``irmap.benchmarks`` entry points; ``framework/bench.py`` runs them).

One module per benchmark, named as the command: :mod:`.sim` (the simulator's
real-time factor), :mod:`.learners` (each learned model's time per step),
:mod:`.grid` (the grid's patches per second, in process and through a real
grid node). They measure the code of the other packages and so import them;
nothing imports them. ``benchmarks/README.md`` says how each measures, and the
numbers.
"""
