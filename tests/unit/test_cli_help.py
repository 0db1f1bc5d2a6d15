"""`rws run --help` and `rws record --help` explain themselves instead of failing with a usage error."""
import re

import pytest

from rws.cli import main


def test_rws_run_help_lists_the_services_and_not_record(capsys):
    assert main(["run", "--help"]) == 0
    out = capsys.readouterr().out
    assert "grapher" in out and "router" in out and "rws run SERVICE --help" in out
    choices = set(re.search(r"\{([a-z,]+)\}", out).group(1).split(","))
    assert choices == {"router", "recorder", "segmenter", "featurizer", "tracker", "grapher", "trainer"}


def test_rws_run_service_help_reaches_the_services_own_flags(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["run", "grapher", "--help"])
    assert exit_.value.code == 0
    assert "--horizon" in capsys.readouterr().out


def test_rws_record_help_shows_its_flags_without_cpu_options(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["record", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "--key" in out and "--duration" in out
    assert "--threads" not in out and "--nice" not in out
