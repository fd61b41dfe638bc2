"""Print the example datagrams of docs/protocol.md section 14 (one per message type) as Markdown.

    python scripts/protocol_examples.py > /tmp/examples.md

The examples use fixed keys, nonces and sequence numbers, so the output is the same every time;
tests/test_protocol_doc.py decodes the blocks in the document and re-encodes them byte for byte.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack
import numpy as np

from extods.operation.measure import encode_measurement
from extods.protocol.period_data import PeriodData, encode_period
from extods.wire import (
    Broadcast,
    Challenge,
    ClockProbe,
    ClockReply,
    Codec,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello2,
    LocalUpdate,
    Measurement,
    MeasureRequest,
    PeriodAck,
    PeriodChunk,
    SetpointsAck,
    Shutdown,
    padded_hello,
)
from extods.wire.body import HANDSHAKE, MSG_TYPE_OF, MsgType, encode_body
from extods.wire.fragments import split_body

KEY = bytes(range(32))
AGENT = 2
NONCE_A = bytes(range(0xA0, 0xB0))
NONCE_C = bytes(range(0xC0, 0xD0))
COOKIE = bytes(range(0x10, 0x20))
FRESH = bytes(range(0xF0, 0x100))

BROADCAST = Broadcast(iteration=7, tau=np.array([1.0, 0.25, -0.125]), lam=np.array([0.5, 0.0, -2.0]), t1=1765650001.25)
# the same Broadcast in two fragments of 32 bytes of body each (section 18): seq 40 and 41, iteration 7 in both headers
FRAGMENTS = split_body(int(MsgType.BROADCAST), msgpack.packb(encode_body(BROADCAST), use_bin_type=True), 32)
ITERATION = {"final-setpoints": 171, "fragment-0": 7, "fragment-1": 7}  # header iterations besides the messages'

EXAMPLES: list[tuple[str, int, Any, int]] = [  # name, sender, message, seq (session messages)
    ("hello", AGENT, padded_hello(AGENT, NONCE_A, "extods 0.1.0"), 0),
    ("hello-fresh", AGENT, padded_hello(AGENT, NONCE_A, "extods 0.1.0", FRESH), 0),
    ("challenge", 0, Challenge(nonce_a=NONCE_A, nonce_c=NONCE_C, cookie=COOKIE, fresh=FRESH), 0),
    ("hello2", AGENT, Hello2(nonce_a=NONCE_A, nonce_c=NONCE_C, cookie=COOKIE), 0),
    ("config-chunk", 0, ConfigChunk(config_id=1, index=0, count=2, data=bytes.fromhex("82a46172656102")), 1),
    ("config-ack", AGENT, ConfigAck(config_id=1, below=2, ready=True), 1),
    ("config-ack-selective", AGENT, ConfigAck(config_id=1, below=3, selective=(5, 6, 9)), 2),
    ("clock-probe", 0, ClockProbe(t1=1765650000.5), 3),
    ("clock-reply", AGENT, ClockReply(t1=1765650000.5, t2=1765650000.53125, t3=1765650000.5322266), 2),
    ("broadcast", 0, BROADCAST, 10),
    ("local-update", AGENT, LocalUpdate(iteration=7, gamma=np.array([0.998046875, 0.25, -0.0625]),
                                        t2=1765650001.28125, t3=1765650001.40625, t_lo_s=0.125, status="Solved",
                                        objective=0.015625, pv=np.array([25.5, 25.5, -4.25, 0.0])), 10),
    ("final-setpoints", 0, FinalSetpoints(converged=True, setpoints=(("pv3", "a", 25.5, -4.25),
                                                                       ("pv3", "b", 25.5, 0.0)), period=5), 20),
    ("setpoints-ack", AGENT, SetpointsAck(count=2), 20),
    ("shutdown", 0, Shutdown(reason="done"), 21),
    ("period-chunk", 0, PeriodChunk(period=5, index=0, count=1, data=encode_period(PeriodData(
        5, 1765650000.0, 900.0, b_index=[3, 4], b_value=[0.0125, -0.5], ub_index=[40], ub_value=[0.0031],
        lb_index=[], lb_value=[]))), 30),
    ("period-ack", AGENT, PeriodAck(period=5, below=1, ready=True), 30),
    ("measure-request", 0, MeasureRequest(period=6, t_start=1765650900.0, period_s=900.0), 31),
    ("measurement", AGENT, Measurement(period=6, data=encode_measurement(load_kw={"l7": [12.5, 12.5]},
                                                                         pv_kw_available={"pv3": 40.25})), 31),
    ("fragment-0", 0, FRAGMENTS[0], 40),
    ("fragment-1", 0, FRAGMENTS[1], 41),
]


def _json_value(value: Any) -> Any:
    if isinstance(value, bytes):
        return {"hex": value.hex()}
    if isinstance(value, np.ndarray):
        return [float(v) for v in value]
    if isinstance(value, tuple):
        return [_json_value(v) for v in value]
    return value


def block(name: str, sender: int, msg: Any, seq: int) -> str:
    codec = Codec(sender_id=sender, keys={AGENT: KEY})
    peer = AGENT if sender == 0 else 0
    handshake = type(msg) in HANDSHAKE
    if not handshake:
        codec.open_session(peer, NONCE_A, NONCE_C, initial_seq=seq)
    iteration = ITERATION.get(name, 0)
    data = codec.encode(msg, to=peer, iteration=iteration)
    spec: dict[str, Any] = {"key": KEY.hex(), "agent": AGENT}
    if not handshake:
        spec |= {"nonce_a": NONCE_A.hex(), "nonce_c": NONCE_C.hex()}
    spec |= {
        "session_id": f"0x{int.from_bytes(data[4:12], 'big'):016x}",
        "sender_id": sender,
        "seq": 0 if handshake else seq,
        "iteration": int.from_bytes(data[22:26], "big"),
        "msg_type": int(MSG_TYPE_OF[type(msg)]),
    }
    # an optional field left empty is not on the wire (LocalUpdate's kpi): not in the example either
    fields = {"type": type(msg).__name__} | {k: _json_value(v) for k, v in vars(msg).items()
                                             if not (k == "kpi" and not v)}
    lines = [f"#### `{name}` ({len(data)} bytes)", "", "```json wire-example", "{"]
    items = [*spec.items(), ("message", fields)]
    for i, (k, v) in enumerate(items):
        comma = "," if i < len(items) - 1 else ""
        lines.append(f'  "{k}": {json.dumps(v, ensure_ascii=False)}{comma}')
    lines += ["}", "```", "", "```hex"]
    hexed = data.hex(" ")
    width = 16 * 3
    lines += [hexed[i:i + width].strip() for i in range(0, len(hexed), width)]
    lines += ["```", ""]
    return "\n".join(lines)


def main() -> None:
    print("\n".join(block(*ex) for ex in EXAMPLES))


if __name__ == "__main__":
    main()
