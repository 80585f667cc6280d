"""What an observer may see of a step: an allow-list (guard.log.records.PUBLIC_FIELDS)."""

from __future__ import annotations

from guard.log.records import PUBLIC_FIELDS, STEP_SCHEMA, public_decision

#: The step record's fields that are (or follow from) the state or the inputs: they reveal the start.
PRIVATE = {"x", "xhat", "x_measured", "u_ai", "u", "uhat", "barrier", "barrier_o"}


def test_every_field_of_the_step_record_is_decided_public_or_private() -> None:
    """A field added to the record is neither until someone decides, here: this test then fails."""
    fields = set(STEP_SCHEMA["properties"])
    assert fields - PUBLIC_FIELDS == PRIVATE
    assert fields >= PUBLIC_FIELDS and not PUBLIC_FIELDS & PRIVATE


def test_a_new_field_is_not_published() -> None:
    record = {f: 1.0 for f in STEP_SCHEMA["properties"]} | {"x_filtered": [1.0, 2.0], "margin": -0.01}
    out = public_decision(record)
    assert set(out) == PUBLIC_FIELDS
    assert "x_filtered" not in out and "margin" not in out and not PRIVATE & set(out)
