"""One BLAS thread per ``lmsim`` process unless the environment asks for more (imported before numpy).

The nodes work on small matrices (an EKF with 20 landmarks is 43 x 43; the sim, the tour and the
recorder on vectors of a few dozen), where OpenBLAS's worker threads gain nothing and spin while they
wait for work: on a machine whose cores the nodes share (the demo: sim, filters and recorder on two
cores), that spinning takes the CPU the other nodes need. Measured on the 5,000-step default demo:
the worker threads of the filter process used 0.18 s of CPU, those of the demo process 0.2 s.

Only defaults: ``OPENBLAS_NUM_THREADS=4 lmsim filter ...`` (or OMP_/MKL_) still gives a filter on a
large map the threads of a free machine. The demo's children inherit the setting with the environment.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
