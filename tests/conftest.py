import os

# Before numpy loads anywhere: tiny matrices, and threaded BLAS only adds contention.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
