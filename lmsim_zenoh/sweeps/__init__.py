"""``lmsim batch``: Monte-Carlo sweeps over launch files, scenarios, noise profiles and seeds.

* :mod:`.sweep`: the sweep file and the runs it plans (plain, picklable RunSpecs);
* :mod:`.engines`: one run, in-process (the node logics on a LocalBus) or on the bus (``lmsim demo
  --headless``), returned as the run's files: the Dask task;
* :mod:`.results`: the runs' folders, results.csv and results.md; :mod:`.plot`: results.png (OpenCV);
* :mod:`.runner`: skip what is done, make the rest, progress, results; :mod:`.cluster`: Dask.
"""
