"""Running engine calls off the request path: the Executor protocol and its backends.

``base`` holds the protocol, tasks and outcomes; ``pool`` the local process
pool (the default); ``dask_cluster`` a Dask backend (needs the ``dask`` extra,
so it is not imported here); ``threads`` the per-process BLAS limit.
"""

from .base import Executor, OnProgress, OnStart, QueueFull, Reporter, Task, TaskTimeout, WorkerDied, ping
from .pool import PoolExecutor

__all__ = ["Executor", "OnProgress", "OnStart", "PoolExecutor", "QueueFull", "Reporter", "Task", "TaskTimeout",
           "WorkerDied", "ping"]
