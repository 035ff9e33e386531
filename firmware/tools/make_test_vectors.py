#!/usr/bin/env python3
"""Regenerate firmware/test_vectors.json (the shared C/Python protocol vectors).

Deliberately independent of common/protocol.py and of the C core: frames are packed with
`struct` and the CRC comes from `binascii.crc_hqx(data, 0xFFFF)`, which is CRC-16/CCITT-FALSE.
Both implementations are then tested against the JSON this writes.

    python3 firmware/tools/make_test_vectors.py            # rewrite the file
    python3 firmware/tools/make_test_vectors.py --check    # exit 1 if the file is out of date
"""

from __future__ import annotations

import argparse
import binascii
import json
import struct
import sys
from pathlib import Path
from typing import Any

OUT = Path(__file__).resolve().parents[1] / "test_vectors.json"
VERSION = 1


def crc(data: bytes) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


def cmd_body(car_id: int, seq: int, speed: int, steer: int, flags: int, version: int = VERSION) -> bytes:
    return struct.pack("<BBHhhB", version, car_id, seq, speed, steer, flags)


def seal(body: bytes) -> bytes:
    return body + struct.pack("<H", crc(body))


def telem_body(car_id: int, state: int, mv: int, seq: int, trips: int, rej: int, version: int = VERSION) -> bytes:
    return struct.pack("<BBBHHHH", version, car_id, state, mv, seq, trips, rej)


def build() -> dict[str, Any]:
    valid = [
        ("neutral", 1, 0, 0, 0, False),
        ("forward_left", 3, 1000, 1000, 250, False),
        ("reverse_right_seq_max", 7, 65535, -800, -400, False),
        ("stop", 1, 42, 0, 0, True),
        ("stop_with_nonzero_fields", 2, 5, 500, 100, True),
        ("wire_limits_positive", 254, 32768, 5000, -1000, False),
        ("wire_limits_negative", 0, 1, -5000, 1000, False),
        ("car_id_255", 255, 513, 1, -1, False),
    ]
    command_valid = [
        {
            "name": n,
            "fields": {"car_id": c, "seq": s, "speed_mm_s": v, "steer_mrad": d, "stop": st},
            "hex": seal(cmd_body(c, s, v, d, 1 if st else 0)).hex(),
        }
        for n, c, s, v, d, st in valid
    ]
    good = seal(cmd_body(3, 1000, 1000, 250, 0))
    flipped = bytearray(good)
    flipped[4] ^= 0x01
    swapped_crc = good[:9] + good[9:][::-1]
    assert swapped_crc != good
    command_invalid = [
        ("empty", b"", "LENGTH"),
        ("truncated_10", good[:10], "LENGTH"),
        ("truncated_1", good[:1], "LENGTH"),
        ("one_extra_byte", good + b"\x00", "LENGTH"),
        ("twenty_bytes", good + bytes(9), "LENGTH"),
        ("crc_low_byte_flipped", good[:9] + bytes([good[9] ^ 0xFF]) + good[10:], "CRC"),
        ("payload_bit_flip", bytes(flipped), "CRC"),
        ("crc_big_endian", swapped_crc, "CRC"),
        ("all_zero", bytes(11), "CRC"),
        ("version_0", seal(cmd_body(3, 1000, 1000, 250, 0, version=0)), "VERSION"),
        ("version_2", seal(cmd_body(3, 1000, 1000, 250, 0, version=2)), "VERSION"),
        ("reserved_flag_0x02", seal(cmd_body(3, 1000, 1000, 250, 0x02)), "FLAGS"),
        ("reserved_flag_0x81", seal(cmd_body(3, 1000, 1000, 250, 0x81)), "FLAGS"),
        ("speed_5001", seal(cmd_body(3, 1000, 5001, 0, 0)), "RANGE"),
        ("speed_minus_5001", seal(cmd_body(3, 1000, -5001, 0, 0)), "RANGE"),
        ("steer_1001", seal(cmd_body(3, 1000, 0, 1001, 0)), "RANGE"),
        ("steer_minus_32768", seal(cmd_body(3, 1000, 0, -32768, 0)), "RANGE"),
        ("stop_with_out_of_range_speed", seal(cmd_body(3, 1000, 32767, 0, 1)), "RANGE"),
    ]
    encode_invalid = [
        {
            "name": "speed_5001",
            "fields": {"car_id": 1, "seq": 0, "speed_mm_s": 5001, "steer_mrad": 0, "stop": False},
            "error_mentions": "speed_mm_s",
            "c_representable": True,
        },
        {
            "name": "steer_minus_1001",
            "fields": {"car_id": 1, "seq": 0, "speed_mm_s": 0, "steer_mrad": -1001, "stop": False},
            "error_mentions": "steer_mrad",
            "c_representable": True,
        },
        {
            "name": "seq_65536",
            "fields": {"car_id": 1, "seq": 65536, "speed_mm_s": 0, "steer_mrad": 0, "stop": False},
            "error_mentions": "seq",
            "c_representable": False,
        },
        {
            "name": "seq_negative",
            "fields": {"car_id": 1, "seq": -1, "speed_mm_s": 0, "steer_mrad": 0, "stop": False},
            "error_mentions": "seq",
            "c_representable": False,
        },
        {
            "name": "car_id_256",
            "fields": {"car_id": 256, "seq": 0, "speed_mm_s": 0, "steer_mrad": 0, "stop": False},
            "error_mentions": "car_id",
            "c_representable": False,
        },
    ]
    seq = [
        (0, 1, "OK"),
        (100, 101, "OK"),
        (100, 100, "SEQ_REPLAY"),
        (100, 99, "SEQ_STALE"),
        (65535, 0, "OK"),
        (65535, 1, "OK"),
        (65530, 5, "OK"),
        (5, 65530, "SEQ_STALE"),
        (0, 32767, "OK"),
        (0, 32768, "SEQ_STALE"),
        (0, 32769, "SEQ_STALE"),
        (32768, 0, "SEQ_STALE"),
        (1, 32768, "OK"),
        (65535, 65535, "SEQ_REPLAY"),
    ]
    telem_valid = [
        ("driving", 3, 2, 3912, 1000, 2, 17),
        ("disconnected_zeros", 1, 0, 0, 0, 0, 0),
        ("watchdog_saturated", 254, 4, 65535, 65535, 65535, 65535),
    ]
    telemetry_valid = [
        {
            "name": n,
            "fields": {
                "car_id": c,
                "state": st,
                "battery_mv": mv,
                "last_seq": s,
                "watchdog_trips": t,
                "rejected_frames": r,
            },
            "hex": seal(telem_body(c, st, mv, s, t, r)).hex(),
        }
        for n, c, st, mv, s, t, r in telem_valid
    ]
    tgood = seal(telem_body(3, 2, 3912, 1000, 2, 17))
    telemetry_invalid = [
        ("truncated_12", tgood[:12], "LENGTH"),
        ("command_length", tgood[:11], "LENGTH"),
        ("bad_crc", tgood[:11] + bytes([tgood[11] ^ 0x55]) + tgood[12:], "CRC"),
        ("version_2", seal(telem_body(3, 2, 3912, 1000, 2, 17, version=2)), "VERSION"),
        ("state_5", seal(telem_body(3, 5, 3912, 1000, 2, 17)), "RANGE"),
    ]
    # A stateful run on car 3 (connected at t=0). Expected results follow up2s_car_on_frame.
    f = lambda car, s, v, d, st=0: seal(cmd_body(car, s, v, d, st)).hex()  # noqa: E731
    car_scenario = {
        "car_id": 3,
        "steps": [
            {"hex": f(3, 10, 500, 0), "now_ms": 0, "result": "OK", "state": "DRIVING"},
            {"hex": f(3, 10, 500, 0), "now_ms": 10, "result": "SEQ_REPLAY", "state": "DRIVING"},
            {"hex": f(3, 9, 500, 0), "now_ms": 20, "result": "SEQ_STALE", "state": "DRIVING"},
            {"hex": f(4, 11, 500, 0), "now_ms": 30, "result": "CAR_ID", "state": "DRIVING"},
            {"hex": good[:10].hex(), "now_ms": 40, "result": "LENGTH", "state": "DRIVING"},
            {"hex": f(3, 11, -300, 100), "now_ms": 50, "result": "OK", "state": "DRIVING"},
            {"hex": f(3, 40000, 300, 0), "now_ms": 60, "result": "SEQ_STALE", "state": "DRIVING"},
            {"hex": f(3, 12, 0, 0, 1), "now_ms": 70, "result": "OK", "state": "STOPPED"},
            {"hex": f(3, 65535, 0, 0), "now_ms": 80, "result": "SEQ_STALE", "state": "STOPPED"},
            {"hex": f(3, 32779, 100, 0), "now_ms": 90, "result": "OK", "state": "DRIVING"},
            {"hex": f(3, 65535, 100, 0), "now_ms": 100, "result": "OK", "state": "DRIVING"},
            {"hex": f(3, 0, 100, 0), "now_ms": 110, "result": "OK", "state": "DRIVING"},
            {"hex": f(3, 65535, 100, 0), "now_ms": 120, "result": "SEQ_STALE", "state": "DRIVING"},
        ],
    }
    return {
        "description": "Shared test vectors for the up2speed BLE command link; see firmware/PROTOCOL.md. "
        "Generated by firmware/tools/make_test_vectors.py. Hex strings are the exact bytes on the wire.",
        "protocol_version": VERSION,
        "command_len": 11,
        "telemetry_len": 13,
        "error_codes": {
            "OK": 0,
            "LENGTH": 1,
            "CRC": 2,
            "VERSION": 3,
            "FLAGS": 4,
            "RANGE": 5,
            "CAR_ID": 6,
            "SEQ_REPLAY": 7,
            "SEQ_STALE": 8,
            "NOT_CONNECTED": 9,
        },
        "states": {"DISCONNECTED": 0, "IDLE": 1, "DRIVING": 2, "STOPPED": 3, "WATCHDOG": 4},
        "crc": [
            {"ascii": "123456789", "crc": 0x29B1},
            {"ascii": "", "crc": 0xFFFF},
            {"ascii": "A", "crc": crc(b"A")},
        ],
        "command_valid": command_valid,
        "command_invalid": [{"name": n, "hex": b.hex(), "error": e} for n, b, e in command_invalid],
        "encode_invalid": encode_invalid,
        "seq": [{"last": a, "next": b, "result": r} for a, b, r in seq],
        "telemetry_valid": telemetry_valid,
        "telemetry_invalid": [{"name": n, "hex": b.hex(), "error": e} for n, b, e in telemetry_invalid],
        "car_scenario": car_scenario,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if test_vectors.json differs")
    args = ap.parse_args()
    text = json.dumps(build(), indent=1) + "\n"
    if args.check:
        if OUT.read_text() != text:
            print(f"{OUT} is out of date; run {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
