"""The thread policy (common/threads.py): threads from the CPUs a process may use and its role, no spinning."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from common import threads


def run_python(code: str, env: dict | None = None) -> str:
    environment = {k: v for k, v in os.environ.items() if k != threads.WAIT_POLICY_ENV}
    environment.update(env or {})
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=environment)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_threads_follow_role_affinity_and_override():
    assert threads.threads_for(threads.COMPUTE, cpus=6) == 6
    assert threads.threads_for(threads.LIGHT, cpus=6) == 1
    assert threads.threads_for(threads.LIGHT, override=3, cpus=6) == 3
    assert threads.threads_for(threads.COMPUTE) == len(os.sched_getaffinity(0))
    with pytest.raises(ValueError):
        threads.threads_for("heavy")
    with pytest.raises(ValueError):
        threads.threads_for(threads.COMPUTE, override=0)


def test_affinity_mask_bounds_a_compute_process():
    # a process limited to one CPU (as by taskset or a cpuset) computes with one thread
    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from common import threads; print(threads.usable_cpus(), threads.threads_for(threads.COMPUTE), "
            "threads.apply_thread_policy(threads.COMPUTE, uses_torch=True)); "
            "import torch; print(torch.get_num_threads())")
    assert run_python(code).split() == ["1", "1", "1", "1"]


def test_passive_wait_is_set_before_torch_loads_openmp():
    # importing the services (or rws) package sets it before any stage imports torch
    assert run_python("import os, services, torch; print(os.environ['OMP_WAIT_POLICY'])") == "PASSIVE"
    assert run_python("import os, rws; print(os.environ['OMP_WAIT_POLICY'])") == "PASSIVE"
    # too late once torch is loaded, and said so; an explicit choice in the environment is kept
    assert run_python("import torch; from common import threads; print(threads.prefer_passive_wait())") == "False"
    assert run_python("import os, services; print(os.environ['OMP_WAIT_POLICY'])",
                      {"OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE"


def test_onnxruntime_and_openvino_get_the_same_threads_without_spinning():
    pytest.importorskip("onnxruntime")
    options = threads.onnxruntime_session_options(3)
    assert options.intra_op_num_threads == 3 and options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert options.get_session_config_entry("session.inter_op.allow_spinning") == "0"
    config = threads.openvino_config(2)
    assert config["INFERENCE_NUM_THREADS"] == 2 and config["INFERENCE_PRECISION_HINT"] == "f32"
    assert config["ENABLE_CPU_PINNING"] is False


def test_service_threads_flag_defaults_to_the_role():
    import argparse
    from common.runtime import add_service_arguments
    parser = argparse.ArgumentParser()
    add_service_arguments(parser)
    assert parser.parse_args([]).threads is None
    assert parser.parse_args(["--threads", "2"]).threads == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["--threads", "0"])


def test_opencv_pool_follows_the_policy():
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one usable CPU: a limit of one thread is OpenCV's default here")
    code = ("import cv2; from common import threads; print(cv2.getNumThreads()); "
            "threads.apply_thread_policy(threads.LIGHT); print(cv2.getNumThreads()); "
            "threads.apply_thread_policy(threads.LIGHT, 2); print(cv2.getNumThreads())")
    assert run_python(code).split()[1:] == ["1", "2"]


def test_open3d_pool_follows_the_policy_whichever_comes_first():
    # open3d 0.20 computes on oneTBB, which OMP_NUM_THREADS and threadpoolctl do not reach
    open3d = pytest.importorskip("open3d")
    if not hasattr(open3d.utility, "set_max_threads"):
        pytest.skip(f"open3d {open3d.__version__} has no thread limit of its own (it runs on OpenMP)")
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one usable CPU: a limit of one thread is open3d's default here")
    policy_first = ("from common import threads; threads.apply_thread_policy(threads.LIGHT); "
                    "import services.recorder.render, open3d; print(open3d.utility.get_max_threads())")
    import_first = ("import services.recorder.render, open3d; from common import threads; "
                    "print(open3d.utility.get_max_threads()); threads.apply_thread_policy(threads.LIGHT); "
                    "print(open3d.utility.get_max_threads()); threads.apply_thread_policy(threads.LIGHT, 2); "
                    "print(open3d.utility.get_max_threads())")
    assert run_python(policy_first) == "1"
    cpus = len(os.sched_getaffinity(0))
    assert run_python(import_first).split() == [str(cpus), "1", "2"]
