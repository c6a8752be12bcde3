import json
import logging

import pytest

from arpctl.util.errors import DataError
from arpctl.util.jsonl import read_jsonl

LINES = [json.dumps({"epoch": 1, "loss": 0.5}), "", '{"epoch": 2, "lo', json.dumps({"epoch": True}),
         json.dumps({"epoch": 3})]


@pytest.fixture
def path(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("\n".join(LINES) + "\n")
    return path


def test_missing_file_is_empty(tmp_path):
    assert read_jsonl(tmp_path / "nope.jsonl") == []


def test_strict_by_default(path):
    with pytest.raises(json.JSONDecodeError):
        read_jsonl(path)
    path.write_text("\n".join([LINES[0], "", LINES[3]]) + "\n")
    assert read_jsonl(path) == [{"epoch": 1, "loss": 0.5}, {"epoch": True}]
    with pytest.raises(DataError, match=r"metrics.jsonl:3: .*numeric \"epoch\""):
        read_jsonl(path, require_number="epoch")


def test_tolerant_skips_cut_lines_silently(path, caplog):
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        assert read_jsonl(path, bad_lines="skip") == [{"epoch": 1, "loss": 0.5}, {"epoch": True}, {"epoch": 3}]
        assert read_jsonl(path, bad_lines="skip", require_number="epoch") == [{"epoch": 1, "loss": 0.5},
                                                                              {"epoch": 3}]
    assert caplog.records == []


def test_warn_names_the_line(path, caplog):
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        assert read_jsonl(path, bad_lines="warn", require_number="epoch") == [{"epoch": 1, "loss": 0.5},
                                                                              {"epoch": 3}]
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2
    assert "metrics.jsonl:3: skipped, not valid JSON" in messages[0]
    assert "metrics.jsonl:4: skipped, expected a JSON object with a numeric \"epoch\"" in messages[1]
