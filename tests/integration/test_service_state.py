"""A restarted grapher or trainer never silently trades its flags for the parameters of its saved state."""
import os

from rws.testing.live import STARTUP_S
from services.grapher.incremental import IncrementalGraph
from services.grapher.params import GraphParams


def _log(pipeline, name: str) -> str:
    with open(os.path.join(pipeline.processes.log_dir, f"{name}.log")) as f:
        return f.read()


def test_a_grapher_started_with_other_flags_than_its_state_refuses_unless_told(pipeline):
    state = pipeline.state_dir("grapher")
    os.makedirs(state)
    IncrementalGraph(GraphParams(horizon=5), 0.25, 0).save(os.path.join(state, "graph.npz"))
    flags = ["--state-dir", state, "--categories", "3", "--horizon", "3"]

    pipeline.start("grapher", *flags)
    assert pipeline.processes.children.pop("grapher").wait(STARTUP_S) == 2
    log = _log(pipeline, "grapher")
    assert "--horizon: saved 5, given 3" in log and "--keep-state" in log and "--reset-state" in log

    pipeline.start("grapher", *flags, "--keep-state")
    pipeline.wait_alive("grapher")
    assert "--keep-state: resuming with the saved parameters, not the flags: --horizon: saved 5, given 3" in \
        _log(pipeline, "grapher")
    pipeline.processes.stop("grapher")     # snapshots the kept parameters (horizon 5) again
    graph, _ = IncrementalGraph.load(os.path.join(state, "graph.npz"))
    assert graph.params.horizon == 5

    pipeline.start("grapher", *flags, "--reset-state")
    pipeline.wait_alive("grapher")
    assert "--reset-state: discarded the saved state" in _log(pipeline, "grapher")
    pipeline.processes.stop("grapher")
    graph, _ = IncrementalGraph.load(os.path.join(state, "graph.npz"))
    assert graph.params.horizon == 3
