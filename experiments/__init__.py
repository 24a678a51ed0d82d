"""The experiment binaries (``python -m experiments.<name>``).

numpy's BLAS runs single-threaded in them unless ``OPENBLAS_NUM_THREADS`` says otherwise:
their numpy products are skinny (the linear probes' ``[M, D] @ [D, <= 21]``), and on a CPU
that XLA or other jobs already keep busy OpenBLAS's threads made them 2-6x slower than one
thread (a 2-core CPU under load 5). This package runs before any binary imports numpy.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
