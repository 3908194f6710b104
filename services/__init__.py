"""Thin process adapters (CLI, zenoh, rerun) over skelcomp_core and protocol."""

import os

# The hot loops are compiled kernels on one thread; BLAS only ever sees tiny matrices here. Its
# worker threads would spin on the second core after each call, the core the packing worker, the
# replay and the decoder need (seen in a profile of the tracker). Set before numpy loads BLAS.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
