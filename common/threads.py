"""How many CPU threads a process computes with, and how its idle threads wait (a shared CPU's policy).

A robot's CPU is always shared (drivers, planners, the pipeline's other
processes). Two things made rws collapse there instead of slowing down:

- **spinning**: an OpenMP worker that runs out of work busy-waits for the
  next parallel region (libgomp's default), burning the time slices a busy
  neighbour needs, and ONNX Runtime's pool does the same by default;
- **too many threads**: an intra-op pool as wide as the machine waits, at
  every operator, for its slowest thread, and on a loaded core that thread
  waits a scheduler period for its turn.

So every process (:func:`apply_thread_policy`, called where services start
and by ``rws eval``):

- sets ``OMP_WAIT_POLICY=PASSIVE`` (idle OpenMP threads sleep at once)
  unless the environment already chose one. libgomp reads it once, when it
  is loaded, i.e. when torch (or scikit-learn, open3d) is first imported, so
  :func:`prefer_passive_wait` runs first of all, from the ``services`` and
  ``rws`` packages' ``__init__``; it reports whether it came in time;
- computes with :func:`threads_for` its role: a ``compute`` process (the
  featurizer, the trainer, ``rws eval``) with every CPU it may use
  (``os.sched_getaffinity``, so ``taskset`` and cgroup cpusets count), a
  ``light`` one (everything else) with one thread; ``--threads N``
  overrides it;
- gives ONNX Runtime (:func:`onnxruntime_session_options`) and OpenVINO
  (:func:`openvino_config`) the same thread count, with spinning off;
- bounds open3d's pool to it too (:func:`limit_open3d_threads`): open3d 0.20
  computes on oneTBB, which reads neither ``OMP_NUM_THREADS`` nor
  threadpoolctl, so without it the synthetic renderer's ray casting ran on
  every core whatever the process's role (the segmenter, which used open3d
  for normals and RANSAC until it computed them itself, did the same).
- bounds OpenCV's pool the same way where cv2 is loaded (``cv2.setNumThreads``):
  its watershed and morphology took a second core in each of the
  segmenter's one-thread workers.

Nothing here imports torch, onnxruntime or openvino unless asked to
configure it (a process without torch must not pay for its import).
"""
from __future__ import annotations

import os
import sys

COMPUTE = "compute"     # the featurizer, the trainer, rws eval: the CNN and the training are the work
LIGHT = "light"         # every other process: per-message logic, one thread
ROLES = (COMPUTE, LIGHT)

WAIT_POLICY_ENV = "OMP_WAIT_POLICY"
PASSIVE = "PASSIVE"
# Modules whose import loads an OpenMP runtime (which reads OMP_WAIT_POLICY then, and never again).
OPENMP_LOADERS = ("torch", "sklearn", "open3d", "onnxruntime", "openvino")

_applied: int | None = None     # the thread count apply_thread_policy set in this process


def usable_cpus() -> int:
    """How many CPUs this process may run on (its affinity mask; os.cpu_count where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def threads_for(role: str, override: int | None = None, cpus: int | None = None) -> int:
    """The intra-op threads of a process with ``role``: ``override`` if given, else all ``cpus`` or 1.

    ``cpus`` defaults to :func:`usable_cpus`. Raises ValueError for an
    unknown role or an override below 1.
    """
    if role not in ROLES:
        raise ValueError(f"unknown thread role {role!r}; choose one of {ROLES}")
    if override is not None:
        if int(override) != override or override < 1:
            raise ValueError(f"threads must be a positive integer, got {override!r}")
        return int(override)
    return (usable_cpus() if cpus is None else max(1, int(cpus))) if role == COMPUTE else 1


def prefer_passive_wait() -> bool:
    """Set OMP_WAIT_POLICY=PASSIVE unless the environment sets a policy; True when it can still take effect.

    It takes effect for an OpenMP runtime loaded after this call; False
    means a module that loads one (torch, scikit-learn, ...) was imported
    before, so that runtime keeps the policy it started with.
    """
    os.environ.setdefault(WAIT_POLICY_ENV, PASSIVE)
    return not any(name in sys.modules for name in OPENMP_LOADERS)


def apply_thread_policy(role: str, override: int | None = None, *, uses_torch: bool = False) -> int:
    """Set this process's threads for ``role`` (see the module doc); returns the thread count.

    torch gets ``torch.set_num_threads`` when ``uses_torch`` or when it is
    already imported; the BLAS and OpenMP pools loaded so far are limited
    with threadpoolctl, and OpenCV's and open3d's pools if they are loaded;
    ONNX Runtime and OpenVINO sessions built afterwards read
    :func:`intra_op_threads`.
    """
    global _applied
    prefer_passive_wait()
    n = threads_for(role, override)
    if uses_torch or "torch" in sys.modules:
        import torch
        torch.set_num_threads(n)
    from threadpoolctl import threadpool_limits
    threadpool_limits(n)
    _applied = n
    if "open3d" in sys.modules:     # else its importer calls limit_open3d_threads once it loads it
        limit_open3d_threads(n)
    if "cv2" in sys.modules:        # the services import it before they start; rws eval's COMPUTE is its default
        sys.modules["cv2"].setNumThreads(n)
    return n


def limit_open3d_threads(n: int | None = None) -> None:
    """Bound open3d's thread pool to ``n`` threads (:func:`intra_op_threads` if None); imports open3d.

    An open3d without ``set_max_threads`` (an older release, on OpenMP, which the wait policy and
    threadpoolctl already reach) is left as it is.
    """
    import open3d
    setter = getattr(open3d.utility, "set_max_threads", None)
    if setter is not None:
        setter(n if n is not None else intra_op_threads())


def intra_op_threads() -> int:
    """The thread count :func:`apply_thread_policy` set, or every usable CPU where it was not called."""
    return _applied if _applied is not None else usable_cpus()


def onnxruntime_session_options(threads: int | None = None):
    """onnxruntime.SessionOptions with ``threads`` intra-op threads (:func:`intra_op_threads` if None), no spinning.

    Operators run one after the other (one inter-op thread), and neither
    pool spins: ``session.intra_op.allow_spinning`` = "0" (and the inter-op
    one), the ONNX Runtime counterpart of a passive OpenMP wait policy.
    """
    import onnxruntime
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads_for(COMPUTE, threads if threads is not None else intra_op_threads())
    options.inter_op_num_threads = 1
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options


def openvino_config(threads: int | None = None, precision: str = "f32") -> dict:
    """OpenVINO CPU compile properties: ``threads`` threads, one stream, ``precision``, threads not pinned to cores.

    Pinning would tie each thread to one core, which is what a shared CPU
    cannot promise; the precision hint is explicit because OpenVINO's default
    on a CPU with bf16 support is bf16, which changes the features.
    """
    return {"INFERENCE_NUM_THREADS": threads_for(COMPUTE, threads if threads is not None else intra_op_threads()),
            "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision,
            "ENABLE_CPU_PINNING": False}
