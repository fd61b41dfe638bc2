"""docs/protocol.md stays true: its example datagrams, session-key example, size table and drop reasons
match the codec."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

import extods.wire as wire
from extods.wire import DROP_REASONS, Broadcast, Codec, LocalUpdate, MsgType
from extods.wire.body import MESSAGE_CLASSES, decode_body

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
EXAMPLE = re.compile(
    r"#### `(?P<name>[\w-]+)` \((?P<size>\d+) bytes\)\s*"
    r"```json wire-example\n(?P<json>.*?)\n```\s*"
    r"```hex\n(?P<hex>.*?)\n```",
    re.DOTALL,
)
ARRAY_FIELDS = {"tau", "lam", "gamma", "pv"}


def _doc() -> str:
    return DOC.read_text(encoding="utf-8")


def _examples() -> list[dict[str, Any]]:
    out = []
    for m in EXAMPLE.finditer(_doc()):
        spec = json.loads(m["json"])
        spec["name"], spec["size"] = m["name"], int(m["size"])
        spec["datagram"] = bytes.fromhex("".join(m["hex"].split()))
        out.append(spec)
    return out


def _message(fields: dict[str, Any]) -> Any:
    """The message a JSON example describes."""
    fields = dict(fields)
    cls = getattr(wire, fields.pop("type"))
    kwargs: dict[str, Any] = {}
    for name, value in fields.items():
        if isinstance(value, dict) and set(value) == {"hex"}:
            value = bytes.fromhex(value["hex"])
        elif name in ARRAY_FIELDS:
            value = np.array(value, dtype=np.float64)
        elif name == "selective":
            value = tuple(value)
        elif name == "setpoints":
            value = tuple(tuple(row) for row in value)
        kwargs[name] = value
    return cls(**kwargs)


def _int(value: int | str) -> int:
    return int(value, 0) if isinstance(value, str) else value


def _codec(ex: dict[str, Any], sender_id: int, *, key: bytes | None = None, seq: int = 1) -> Codec:
    """An endpoint of the example's link, with the example's session open when it names one."""
    agent = ex["agent"]
    codec = Codec(sender_id=sender_id, keys={agent: key or bytes.fromhex(ex["key"])})
    if "nonce_a" in ex:
        codec.open_session(agent if sender_id == 0 else 0, bytes.fromhex(ex["nonce_a"]),
                           bytes.fromhex(ex["nonce_c"]), initial_seq=seq)
    return codec


EXAMPLES = _examples()


def test_every_message_type_has_an_example() -> None:
    assert len(EXAMPLES) >= len(MsgType)
    assert {e["msg_type"] for e in EXAMPLES} == {int(t) for t in MsgType}


@pytest.mark.parametrize("ex", EXAMPLES, ids=[e["name"] for e in EXAMPLES])
def test_example_decodes_to_the_documented_fields(ex: dict[str, Any]) -> None:
    agent, sender = ex["agent"], ex["sender_id"]
    session = _int(ex["session_id"])
    receiver = _codec(ex, agent if sender == 0 else 0)
    assert len(ex["datagram"]) == ex["size"]
    if ex["msg_type"] == MsgType.FRAGMENT:  # one piece alone: held, nothing dropped, and its body as documented
        assert receiver.decode(ex["datagram"]) is None and not receiver.drops
        assert receiver.pending_messages(sender) == 1
        body = msgpack.unpackb(ex["datagram"][26:-16])
        assert decode_body(MsgType.FRAGMENT, body, iteration=ex["iteration"]) == _message(ex["message"])
        return
    got = receiver.decode(ex["datagram"])
    assert got is not None, receiver.drops
    assert got.session_id == session
    assert got.sender_id == sender
    assert got.seq == ex["seq"]
    assert got.iteration == ex["iteration"]
    assert got.msg_type == ex["msg_type"]
    assert type(got.message) is MESSAGE_CLASSES[MsgType(ex["msg_type"])]
    assert got.message == _message(ex["message"])


@pytest.mark.parametrize("ex", EXAMPLES, ids=[e["name"] for e in EXAMPLES])
def test_encoding_the_documented_message_gives_the_documented_bytes(ex: dict[str, Any]) -> None:
    agent, sender = ex["agent"], ex["sender_id"]
    codec = _codec(ex, sender, seq=ex["seq"])
    msg = _message(ex["message"])
    data = codec.encode(msg, to=agent if sender == 0 else 0, iteration=ex["iteration"])
    assert data.hex() == ex["datagram"].hex()


def test_fragment_examples_reassemble_to_the_broadcast_example() -> None:
    """Section 18: the two fragment examples, in either order, are the `broadcast` example's message."""
    pieces = [e for e in EXAMPLES if e["name"].startswith("fragment-")]
    broadcast = next(e for e in EXAMPLES if e["name"] == "broadcast")
    assert len(pieces) == 2
    for order in (pieces, pieces[::-1]):
        receiver = _codec(order[0], order[0]["agent"])
        got = [receiver.decode(e["datagram"]) for e in order]
        assert got[0] is None and got[1] is not None and not receiver.drops
        assert got[1].msg_type == MsgType.BROADCAST and got[1].seq == pieces[0]["seq"]
        assert got[1].iteration == broadcast["iteration"] and got[1].message == _message(broadcast["message"])
        assert receiver.pending_messages(0) == 0


def test_example_with_a_wrong_key_fails() -> None:
    ex = EXAMPLES[0]  # a Hello: tagged with the link key
    codec = _codec(ex, 0, key=bytes(32))
    assert codec.decode(ex["datagram"]) is None
    assert codec.drops == {"bad_tag": 1}
    session_example = next(e for e in EXAMPLES if "nonce_a" in e and e["sender_id"] == 0)
    codec = _codec(session_example, session_example["agent"], key=bytes(32))  # another key: another session
    assert codec.decode(session_example["datagram"]) is None
    assert codec.drops == {"wrong_session": 1}


def test_session_key_example_matches_the_codec() -> None:
    from extods.wire.session import derive_session

    section = _doc().split("## 13.", 1)[1].split("\n## ", 1)[0]
    found = dict(re.findall(r"^(uplink key|downlink key|session_id)\s+= (\S+)$", section, re.MULTILINE))
    okm = "".join(re.search(r"okm  = ((?:[0-9a-f]+\s+)+)", section)[1].split())  # type: ignore[index]
    s = derive_session(bytes(range(32)), 2, bytes(range(0xA0, 0xB0)), bytes(range(0xC0, 0xD0)))
    assert found == {"uplink key": s.uplink_key.hex(), "downlink key": s.downlink_key.hex(),
                     "session_id": f"0x{s.session_id:016x}"}
    assert okm == s.uplink_key.hex() + s.downlink_key.hex() + f"{s.session_id:016x}"
    info = re.search(r"^info = ([0-9a-f]+)", section, re.MULTILINE)[1]  # type: ignore[index]
    assert bytes.fromhex(info) == b"extods v2\x00\x02"
    assert all(e["session_id"] == f"0x{s.session_id:016x}" for e in EXAMPLES if "nonce_a" in e)


def test_size_table_matches_the_codec() -> None:
    rows = re.findall(r"^\| (\d+) \| (\d+) \| (\d+) \|$", _doc(), re.MULTILINE)
    assert [int(r[0]) for r in rows] == [6, 24, 40, 48, 96]
    key = bytes(32)
    coord, agent = Codec(sender_id=0, keys={1: key}), Codec(sender_id=1, keys={1: key})
    coord.open_session(1, bytes(16), bytes(16))
    agent.open_session(0, bytes(16), bytes(16))
    for n, b_bytes, u_bytes in rows:
        n = int(n)
        b = Broadcast(iteration=171, tau=np.ones(n), lam=np.ones(n), t1=1.7e9)
        u = LocalUpdate(
            iteration=171, gamma=np.ones(n), t2=1.7e9, t3=1.7e9, t_lo_s=0.1, status="optimal", objective=1.0
        )
        assert len(coord.encode(b, to=1)) == int(b_bytes)
        assert len(agent.encode(u, to=0)) == int(u_bytes)


def test_drop_reason_table_lists_exactly_the_codec_reasons() -> None:
    section = _doc().split("## 11.", 1)[1].split("\n## ", 1)[0]
    table = [line for line in section.splitlines() if re.match(r"^\| \d \|", line)]
    named = {name for line in table for name in re.findall(r"`(\w+)`", line.rsplit("|", 2)[1])}
    assert named == set(DROP_REASONS)


def test_header_layout_in_the_doc_matches_the_codec() -> None:
    from extods.wire.codec import HEADER, HEADER_SIZE, MAGIC, SENDER_OFFSET, TAG_SIZE, VERSION

    doc = _doc()
    assert f'`"{HEADER.format}"` ({HEADER_SIZE} bytes)' in doc
    assert f"| {SENDER_OFFSET} | 2 | sender_id |" in doc
    assert f'`{MAGIC.hex(" ")}` (ASCII "{MAGIC.decode()}")' in doc
    assert f"| 2 | 1 | version | u8 | `{VERSION}` |" in doc
    assert f"bytes 0 .. 26+n-1), first {TAG_SIZE} bytes" in doc


def test_payload_tables_list_exactly_the_keys_of_a_real_payload() -> None:
    import msgpack

    from extods.case.config import load_config
    from extods.case.prepared import prepare_case

    doc = _doc().split("## 9.", 1)[1].split("\n## ", 1)[0]
    top, qp_part = doc.split("### 9.2", 1)

    def keys(text: str) -> set[str]:
        return {k for row in re.findall(r"^\| (`[^|]+`) \|", text, re.MULTILINE) for k in re.findall(r"`(\w+)`", row)}

    case = prepare_case(load_config(Path(__file__).resolve().parents[1] / "configs" / "ieee123_5area.toml"))
    body = msgpack.unpackb(case.payloads[2], raw=False)
    documented = keys(top.split("### 9.2")[0])
    # feeder-dependent; "objective" only for an objective other than the paper's
    assert set(body) <= documented and documented - set(body) <= {"phasors", "neutral_shifts", "objective"}
    assert keys(qp_part.split("### 9.3")[0]) == set(body["qp"])
    assert body["payload_version"] == 2 and body["qp"]["format"] == 1
    a = body["qp"]["a_eq"]
    assert set(a) == {"m", "row", "col", "val"} and set(body["qp"]["soc"]) == {"s", "p", "q"}
    n = body["qp"]["n"]
    assert len(body["qp"]["p_diag"]) == 8 * n and len(a["row"]) == len(a["col"]) == len(a["val"]) // 2


def test_every_run_status_is_documented_and_written_as_its_string(tmp_path: Path) -> None:
    """RunStatus members are the contract strings of docs/results.md, in JSON and CSV alike."""
    import csv

    from extods.protocol.status import RunStatus

    results = (DOC.parent / "results.md").read_text(encoding="utf-8")
    missing = [s.value for s in RunStatus if f"`{s.value}`" not in results]
    assert missing == []
    assert json.dumps({"status": RunStatus.MAX_ITER}) == '{"status": "max_iter"}'
    with open(tmp_path / "x.csv", "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh).writerow([RunStatus.CONVERGED, f"{RunStatus.DEADLINE}"])
    assert (tmp_path / "x.csv").read_text(encoding="utf-8").strip() == "converged,deadline"
    assert RunStatus("registration_timeout") == "registration_timeout"
