"""The operator fault log: catalogue, doc, journal line, repeat folding."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from cellctl.faults import CATALOGUE, FaultLog, catalogue_markdown
from cellctl.log import configure_logging

DOC = Path(__file__).resolve().parent.parent / "docs" / "faults.md"


def test_doc_is_the_catalogue():
    assert DOC.read_text(encoding="utf-8") == catalogue_markdown(), (
        "docs/faults.md is stale: run .venv/bin/python scripts/gen_faults_doc.py")


def test_every_fault_tells_the_operator_what_to_do():
    for code, spec in CATALOGUE.items():
        assert code.isupper() and spec.message.endswith(".") and len(spec.message) < 100
        assert spec.cause and spec.fix


def test_a_fault_is_one_json_line_with_its_action():
    stream = io.StringIO()
    configure_logging("json", "info", stream=stream)
    fault = FaultLog().raise_fault("LINK_STALLED", "nothing for 1 s", "session closed")
    (line,) = stream.getvalue().splitlines()
    record = json.loads(line)
    assert record["event"] == "fault" and record["code"] == "LINK_STALLED"
    assert record["detail"] == "nothing for 1 s" and record["action"] == "session closed"
    assert record["message"] == CATALOGUE["LINK_STALLED"].message == fault.message


def test_repeats_are_counted_not_flooded():
    stream = io.StringIO()
    configure_logging("json", "info", stream=stream)
    log = FaultLog(repeat_s=60.0)
    for _ in range(50):
        log.raise_fault("LINK_REFUSED", "from 10.0.0.9", "connection closed")
    assert len(stream.getvalue().splitlines()) == 1
    assert log.counts["LINK_REFUSED"] == 50 and len(log.recent) == 1


def test_unknown_code_is_a_programming_error():
    with pytest.raises(KeyError):
        FaultLog().raise_fault("NO_SUCH", "", "")
