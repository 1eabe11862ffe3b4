"""The bad-input corpus (`dppipe.testing.bad_input_corpus`): every case through the CLI beside a good
episode. Each must exit with its code and one line naming the file or step and the problem, the good
episodes must complete (and leave their refs), and the store must verify clean afterwards."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from dppipe.cli import app
from dppipe.errors import DppipeError
from dppipe.store import Store
from dppipe.testing import bad_input_corpus
from dppipe.verify import verify_store


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    return root, bad_input_corpus(root / "corpus")


def test_the_corpus_is_large_and_names_are_unique(corpus):
    _, cases = corpus
    assert len(cases) >= 50 and len({c.name for c in cases}) == len(cases)
    assert {c.command for c in cases} == {"ingest", "run"}


def test_every_bad_input_gets_a_one_line_answer_and_loses_nothing(corpus):
    root, cases = corpus
    run = CliRunner().invoke
    missed = []
    for case in cases:
        store = root / "stores" / case.name
        r = run(app, case.argv(store))
        # the entry point prints a DppipeError as one line `error: ...` (tests/test_engine_process.py)
        if r.exception is not None and not isinstance(r.exception, (DppipeError, SystemExit)):
            missed.append(f"{case.name}: raised {type(r.exception).__name__}: {r.exception}")
            continue
        text = r.output + (f"error: {r.exception}\n" if isinstance(r.exception, DppipeError) else "")
        if not case.answered(r.exit_code, text):
            missed.append(f"{case.name}: exit {r.exit_code}: {text.strip().splitlines()[-2:]}")
            continue
        if Path(store).exists():
            st = Store(store)
            lacking = [g for g in case.good if st.get_ref(f"ingest/{g}") is None]
            problems, _ = verify_store(st, fix=False)
            if lacking or problems:
                missed.append(f"{case.name}: good episodes without results {lacking}, verify {problems}")
        elif case.good:
            missed.append(f"{case.name}: no store, so the good episodes {case.good} did not complete")
    assert not missed, "\n".join(missed)
