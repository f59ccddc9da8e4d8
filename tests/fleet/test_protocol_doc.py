"""docs/protocol.md lists every message and field the code has."""

from pathlib import Path

from fleet.messages import protocol_markdown


def test_protocol_doc_matches_code() -> None:
    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    assert protocol_markdown().strip() in doc, "regenerate the tables: python -m fleet.messages"
