"""One place per parameter: every stage's flags are generated from its parameters dataclass."""
from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys

import pytest

from common.params import (AUTO, KEEP, RESET, RESUME, ConfigError, Difference, StateConflict, add_params, flags,
                           param, params_from_args, parse_categories, parse_lam,
                           resolve_saved_state, state_differences, to_argv)
from rws.params import MethodParams
from services.featurizer.extractors import EXTRACTORS, extractor_names
from services.featurizer.featurize import FeaturizerParams
from services.grapher.params import GraphParams
from services.grapher.service import GrapherOptions
from services.recorder.datasets import DATASETS, dataset_names
from services.recorder.presets import PRESETS
from services.segmenter.segment import SegmenterParams
from services.segmenter.service import SegmenterOptions
from services.tracker.live import LiveTrackParams
from services.trainer.params import TrainParams
from services.trainer.service import TrainerOptions


def _service_parser(module: str) -> argparse.ArgumentParser:
    import importlib
    return importlib.import_module(f"services.{module}.service").build_parser()


# (dataclass, the parser whose flags are generated from it)
STAGES = [
    (SegmenterParams, lambda: _service_parser("segmenter")),
    (SegmenterOptions, lambda: _service_parser("segmenter")),
    (FeaturizerParams, lambda: _service_parser("featurizer")),
    (LiveTrackParams, lambda: _service_parser("tracker")),
    (GraphParams, lambda: _service_parser("grapher")),
    (GrapherOptions, lambda: _service_parser("grapher")),
    (TrainParams, lambda: _service_parser("trainer")),
    (TrainerOptions, lambda: _service_parser("trainer")),
]


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {flag: action for action in parser._actions for flag in action.option_strings}


@pytest.mark.parametrize("cls", [c for c, _ in STAGES] + [MethodParams], ids=lambda c: c.__name__)
def test_every_field_has_help_that_does_not_repeat_its_default(cls):
    for f in dataclasses.fields(cls):
        text = f.metadata.get("help")
        assert text and text.strip(), f"{cls.__name__}.{f.name} has no help text"
        assert "(default" not in text, f"{cls.__name__}.{f.name}: the generator appends the default"


@pytest.mark.parametrize("cls, build", STAGES, ids=lambda c: getattr(c, "__name__", ""))
def test_every_generated_flag_defaults_to_the_dataclass_default(cls, build):
    actions = _actions(build())
    defaults = cls()
    for name, flag in flags(cls).items():
        assert flag in actions, f"{flag} of {cls.__name__}.{name} is not a flag"
        action = actions[flag]
        assert action.dest == name
        assert action.default == getattr(defaults, name), (flag, action.default, getattr(defaults, name))
        assert f"(default: {getattr(defaults, name)})".replace("%", "%%") in action.help
    # and parsing no flags gives back the dataclass defaults
    assert params_from_args(cls, build().parse_args([])) == defaults


def test_rws_eval_and_rws_up_flags_come_from_the_same_dataclasses():
    from rws.cli import EVAL_GRAPH, EVAL_METHODS, EVAL_TRAIN, _eval_options, build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    eval_actions, up_actions = _actions(sub["eval"]), _actions(sub["up"])
    for cls, names in ((GraphParams, EVAL_GRAPH), (TrainParams, EVAL_TRAIN), (MethodParams, EVAL_METHODS)):
        for name, flag in flags(cls, only=names).items():
            assert eval_actions[flag].default == getattr(cls(), name), flag
    for name, flag in flags(GraphParams).items():
        assert up_actions[flag].default == getattr(GraphParams(), name), flag
    # the defaults give the offline defaults exactly, and flags reach the right dataclass
    assert _eval_options(parser.parse_args(["eval", "x.mcap"])).methods == MethodParams()
    options = _eval_options(parser.parse_args(["eval", "x.mcap", "--lam", "0.5", "--horizon", "5", "--global-clusters",
                                               "40", "--triplets", "300", "--epochs", "2", "--alpha", "1.5"]))
    assert options.methods.graph == dataclasses.replace(GraphParams(), lam=0.5, horizon=5, n_global_clusters=40)
    assert options.methods.train == dataclasses.replace(TrainParams(), epochs=2, alpha=1.5)
    assert options.methods.n_triplets == 300
    args = parser.parse_args(["up", "--horizon", "5", "--binary"])
    assert to_argv(params_from_args(GraphParams, args)) == ["--horizon", "5", "--binary"]
    grapher = _service_parser("grapher").parse_args(["--horizon", "5", "--binary"])
    assert params_from_args(GraphParams, grapher) == dataclasses.replace(GraphParams(), horizon=5, binary=True)


def test_choices_come_from_the_registries():
    assert extractor_names() == list(EXTRACTORS) and dataset_names() == list(DATASETS)
    from rws.cli import build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert _actions(sub["eval"])["--extractor"].choices == list(EXTRACTORS)
    assert _actions(sub["eval"])["--dataset"].choices == list(DATASETS)
    assert _actions(sub["up"])["--extractor"].choices == list(EXTRACTORS)
    assert list(_actions(sub["synth"])["--preset"].choices) == list(PRESETS)
    assert _actions(_service_parser("featurizer"))["--extractor"].choices == list(EXTRACTORS)
    recorder = _actions(_service_parser("recorder"))
    assert recorder["--dataset"].choices == list(DATASETS)
    assert list(recorder["--synth"].choices) == list(PRESETS)


def test_categories_is_a_positive_int_or_auto():
    assert parse_categories("7") == 7 and parse_categories("auto") == AUTO and parse_categories("AUTO") == AUTO
    for bad in ("0", "-3", "2.5", "many"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_categories(bad)
    assert parse_lam("auto") == AUTO and parse_lam("0.25") == 0.25
    with pytest.raises(argparse.ArgumentTypeError):
        parse_lam("0")
    grapher = _service_parser("grapher")
    assert grapher.parse_args(["--categories", "auto"]).categories == AUTO
    assert grapher.parse_args(["--categories", "4"]).categories == 4


def _cli_parser() -> argparse.ArgumentParser:
    from rws.cli import build_parser
    return build_parser()


@pytest.mark.parametrize("build, before", [
    (lambda: _service_parser("segmenter"), []),
    (lambda: _service_parser("grapher"), []),
    (lambda: _service_parser("trainer"), []),
    (lambda: _service_parser("recorder"), ["--synth", "turntable"]),
    (_cli_parser, ["synth", "--out", "x.mcap"]),
    (_cli_parser, ["demo"]),
], ids=["segmenter", "grapher", "trainer", "recorder", "rws synth", "rws demo"])
def test_a_negative_seed_is_refused_by_the_parser(build, before, capsys):
    """numpy's default_rng and scikit-learn's random_state refuse negative seeds. Refused at the flag: the service
    would otherwise start and then fail every frame (the segmenter's RANSAC) or every label refresh (the grapher)."""
    parser = build()
    assert parser.parse_args(before + ["--seed", "7"]).seed == 7
    with pytest.raises(SystemExit):
        parser.parse_args(before + ["--seed", "-1"])
    assert "--seed: must be >= 0" in capsys.readouterr().err


def test_the_generator_on_a_small_dataclass():
    @dataclasses.dataclass
    class Example:
        size: int = param(3, help="how many.")
        name: str = param("a", flag="--label", choices=lambda: ["a", "b"], help="which one")
        fast: bool = param(False, help="go fast")
        safe: bool = param(True, help="stay safe")
        ratio: float = param(0.5, help="50% of it")

    parser = argparse.ArgumentParser()
    assert add_params(parser, Example) == ["size", "name", "fast", "safe", "ratio"]
    actions = _actions(parser)
    assert actions["--size"].help == "how many (default: 3)"
    assert actions["--label"].choices == ["a", "b"] and actions["--label"].dest == "name"
    assert parser.format_help()   # "%" in a help text is escaped
    args = parser.parse_args(["--size", "4", "--label", "b", "--fast", "--no-safe", "--ratio", "0.25"])
    value = params_from_args(Example, args)
    assert value == Example(4, "b", True, False, 0.25)
    assert params_from_args(Example, parser.parse_args(to_argv(value))) == value
    assert to_argv(Example()) == []
    with pytest.raises(ValueError, match="no help"):
        @dataclasses.dataclass
        class NoHelp:
            x: int = 1
        add_params(argparse.ArgumentParser(), NoHelp)


# ---------------------------------------------------------------- saved state versus flags

def test_state_differences_name_the_flag_and_both_values():
    saved = {**dataclasses.asdict(GraphParams(horizon=5)), "seed": 0}
    given = {**dataclasses.asdict(GraphParams(horizon=3)), "seed": 0, "not_saved": 1}
    differences = state_differences(saved, given, flags(GraphParams))
    assert differences == [Difference("horizon", "--horizon", 5, 3)]
    assert str(differences[0]) == "--horizon: saved 5, given 3"
    assert state_differences(saved, dict(saved), flags(GraphParams)) == []
    assert state_differences({"lam": "auto"}, {"lam": 0.1})[0].flag == "--lam"
    assert state_differences({"binary": True}, {"binary": 1}) != []     # a bool is not an int here


def test_a_restart_with_other_flags_refuses_unless_told_which_to_keep():
    differences = [Difference("horizon", "--horizon", 5, 3)]
    assert resolve_saved_state([]) == RESUME
    with pytest.raises(StateConflict) as raised:
        resolve_saved_state(differences, what="graph.npz")
    message = str(raised.value)
    assert "--horizon: saved 5, given 3" in message and "--keep-state" in message and "--reset-state" in message
    assert isinstance(raised.value, ConfigError) and isinstance(raised.value, ValueError)
    assert resolve_saved_state(differences, keep=True) == KEEP
    assert resolve_saved_state(differences, reset=True) == RESET
    assert resolve_saved_state([], reset=True) == RESET
    with pytest.raises(ConfigError):
        resolve_saved_state(differences, reset=True, keep=True)


def test_grapher_compares_its_saved_graph_with_the_flags(tmp_path):
    from services.grapher.incremental import IncrementalGraph
    from services.grapher.service import saved_graph_differences
    parser = _service_parser("grapher")
    path = str(tmp_path / "graph.npz")
    IncrementalGraph(GraphParams(horizon=5, lam=0.2), 0.25, 7).save(path)
    graph, _ = IncrementalGraph.load(path)
    same = parser.parse_args(["--horizon", "5", "--lam", "0.2", "--seed", "7"])
    assert saved_graph_differences(graph, same) == []
    other = parser.parse_args(["--horizon", "3", "--lam", "0.2", "--seed", "8"])
    assert {(d.flag, d.saved, d.given) for d in saved_graph_differences(graph, other)} == {
        ("--horizon", 5, 3), ("--seed", 7, 8)}


def test_trainer_compares_its_checkpoint_with_the_flags(tmp_path):
    from services.trainer.live import LiveTrainer
    from services.trainer.service import saved_training_differences
    parser = _service_parser("trainer")
    path = str(tmp_path / "checkpoint.pt")
    LiveTrainer(TrainParams(epochs=2, alpha=1.0), 2).save(path)
    trainer = LiveTrainer(TrainParams(), 5)
    trainer.load(path)
    assert saved_training_differences(trainer, parser.parse_args(["--epochs", "2", "--alpha", "1.0",
                                                                  "--epochs-per-batch", "2"])) == []
    differences = saved_training_differences(trainer, parser.parse_args(["--epochs", "2", "--alpha", "1.0"]))
    assert [(d.flag, d.saved, d.given) for d in differences] == [("--epochs-per-batch", 2, 5)]


# ---------------------------------------------------------------- processes that need no torch

def test_the_router_process_does_not_import_torch():
    code = ("import sys, rws.router, common.runtime; common.runtime.limit_threads(1); "
            "rws.router.build_parser().parse_args([]); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False", out.stderr
