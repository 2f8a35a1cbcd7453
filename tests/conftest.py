import os

# Before numpy loads anywhere: tiny matrices, and threaded BLAS only adds contention.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# tests/hil runs inside the VM that tools/hil/run_vm.sh boots (the host kernel has no
# SocketCAN); .ci/run runs it after the host tests.  Not collected elsewhere.
collect_ignore = [] if os.environ.get("RT_HIL") == "1" else ["hil"]
