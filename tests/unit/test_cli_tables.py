"""`rws eval` and `rws demo` print Table I with every method's scores in the same columns."""
from rws.cli import print_tables
from rws.evaluate import MATCHING_METHODS, METHODS
from rws.report import METHOD_TITLES


def _summary(value: float) -> dict:
    return {"mean": value, "std": 0.0, "runs": [value]}


def test_table_one_keeps_its_columns_for_the_longest_method_title(capsys):
    methods = {m: {"acc": _summary(10.0 + i), "ari": _summary(0.5), "nmi": _summary(0.25)}
               for i, m in enumerate(METHODS)}
    results = {"modes": {"given": {"n_masks": 4, "n_sequences": 2, "n_videos": 2, "skipped": {},
                                   "methods": methods,
                                   "matching": {m: {"f_beta": 0.5} for m in MATCHING_METHODS}}}}
    print_tables(results)
    lines = capsys.readouterr().out.splitlines()
    header = next(line for line in lines if line.startswith("Table I"))
    rows = [next(line for line in lines if line.startswith(METHOD_TITLES[m] + " ")) for m in METHODS]
    # each row: the title, then ACC right-aligned where the header's "ACC %" ends
    acc_end = header.index("ACC %") + len("ACC %")
    for i, (m, row) in enumerate(zip(METHODS, rows)):
        assert row[:acc_end].rstrip().endswith(f"{10.0 + i:.1f}"), row
        assert row[acc_end:].split() == ["0.500", "0.250"], row
    longest = max((METHOD_TITLES[m] for m in METHODS), key=len)
    assert len(longest) > 42   # the width the column had before, which pushed the longer titles' scores right
