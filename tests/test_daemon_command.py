"""The command queryable's payload parsing (daemon.status.parse_command): every payload gets a
command or a one-line reason, never an exception, and the reason is short whatever was sent."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.status import COMMAND_MAX_BYTES, COMMANDS, parse_command


@pytest.mark.parametrize("name", COMMANDS)
def test_each_command_parses(name):
    assert parse_command(json.dumps({"command": name}).encode()) == (name, "")
    # Other keys (an operator's note) are ignored.
    assert parse_command(json.dumps({"command": name, "by": "gcs-2"}).encode()) == (name, "")


@pytest.mark.parametrize("raw", [
    b"", b"null", b"[]", b"42", b'"pause"', b"{]", b"\xff\xfe", b"{" * 100 + b"}" * 100,
    b"[" * 100_000 + b"]" * 100_000,  # deeper than the decoder's recursion limit (was: no reply at all)
    b'{"command": ' + b"[" * 50_000 + b"]" * 50_000 + b"}",
    b'{"command": 1' + b"0" * 5000 + b"}",  # past the int-digits limit
])
def test_what_is_not_a_command_object_is_refused_in_one_line(raw):
    cmd, err = parse_command(raw)
    assert cmd is None and err and "\n" not in err and len(err) <= 200


def test_an_unknown_command_is_quoted_short():
    """A megabyte command name is not echoed back to the ground link (it was, in full)."""
    cmd, err = parse_command(json.dumps({"command": "x" * 30_000}).encode())
    assert cmd is None and err.startswith("unknown command 'xxx") and "(30002 characters)" in err and len(err) < 200
    assert parse_command(b'{"command": "PAUSE"}') == (None, "unknown command 'PAUSE'; expected one of "
                                                           "start, pause, resume, return, replan")


def test_a_message_over_the_size_limit_is_refused_before_decoding():
    raw = json.dumps({"command": "pause", "pad": "x" * COMMAND_MAX_BYTES}).encode()
    assert parse_command(raw) == (None, f"command message of {len(raw)} bytes; at most {COMMAND_MAX_BYTES}")


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(["command", "x"]), inner, max_size=3),
    max_leaves=20).map(lambda v: json.dumps(v).encode())))
def test_any_payload_gives_a_command_or_a_short_reason(raw):
    cmd, err = parse_command(raw)
    assert (cmd in COMMANDS and err == "") or (cmd is None and err and "\n" not in err and len(err) <= 200)
