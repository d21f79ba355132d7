"""cdprctl's MCAP writer against foxglove-sdk's context + MCAP writer: speed, chunk durability, reproducibility.

Needs ``pip install foxglove-sdk`` (not a dependency of cdprctl). Prints one
table; ``--json FILE`` also writes the numbers.

- µs per message, writer only: the same serialised control payload handed to
  ``McapWriter.add_message`` and to ``foxglove.Channel.log(bytes, log_time=)``.
- µs per message, whole path: a control-step dict published through a
  cdprctl topic (stamp, number, ``orjson``, write) and through a foxglove
  channel (``orjson`` then ``log``; and the SDK's own JSON encoding of the dict).
- durability: the file as it is on disk right after a chunk flush
  (``RunLog.flush`` / ``MCAPWriter.flush``), rebuilt by ``cdprctl recover``:
  how many of the messages logged before the flush come back.
- reproducibility: the same messages written twice, compared byte for byte.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import tempfile
import timeit
from pathlib import Path

import numpy as np
import orjson

N = 20000


def _control(i: int) -> dict:
    s = np.linspace(0.0, 1.0, 6) + i * 1e-6
    return {
        "t": i * 0.05,
        "s": s,
        "s_star": s,
        "error": s,
        "gain": 1.0,
        "camera_velocity_cmd": s,
        "cable_velocity_cmd": np.linspace(0, 1, 8),
        "tag_center_px": s[:2],
        "clipped": False,
        "holding": False,
    }


def _fox(path_or_stream, chunk_size: int = 256 * 1024):
    """A foxglove context with an MCAP writer and one JSON channel: (writer, channel, context).

    The context must be kept alive: its channels close when it is collected.
    """
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    ctx = foxglove.Context()
    w = foxglove.open_mcap(
        path_or_stream,
        allow_overwrite=True,
        context=ctx,
        writer_options=MCAPWriteOptions(chunk_size=chunk_size, compression_level=1, compression_threads=0),
    )
    ch = foxglove.Channel(
        "/cdpr/control",
        message_encoding="json",
        schema=foxglove.Schema(name="cdprctl.Control", encoding="jsonschema", data=b"{}"),
        context=ctx,
    )
    return w, ch, ctx


def writer_only_us(repeat: int) -> tuple[float, float]:
    """µs per message, serialised payload in hand: cdprctl McapWriter, foxglove Channel.log."""
    from cdprctl.runlog.writer import McapWriter

    payload = orjson.dumps(_control(0), option=orjson.OPT_SERIALIZE_NUMPY)

    def ours():
        w = McapWriter(io.BytesIO())
        w.start()
        ch = w.add_channel("/cdpr/control", "cdprctl.Control", b"{}")
        for i in range(N):
            w.add_message(ch, i, payload, i, i + 1)
        w.finish()

    def fox():
        w, ch, _ctx = _fox(io.BytesIO())
        log = ch.log
        for i in range(N):
            log(payload, log_time=i)
        w.close()

    a = min(timeit.repeat(ours, number=1, repeat=repeat)) / N * 1e6
    b = min(timeit.repeat(fox, number=1, repeat=repeat)) / N * 1e6
    return a, b


def whole_path_us(repeat: int, tmp: Path) -> tuple[float, float, float]:
    """µs per control message from dict to file: cdprctl topic, foxglove (orjson bytes), foxglove (SDK JSON of a dict)."""
    from cdprctl.runlog import RunLog

    msgs = [_control(i) for i in range(N)]
    plain = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in m.items()} for m in msgs]
    dumps, opt = orjson.dumps, orjson.OPT_SERIALIZE_NUMPY

    def ours():
        with RunLog(tmp / "ours.mcap", config_yaml="", flush_interval_s=None) as log:
            publish = log.control.publish
            for i, m in enumerate(msgs):
                publish(i * 0.05, m)

    def fox_bytes():
        w, ch, _ctx = _fox(str(tmp / "fox.mcap"))
        for i, m in enumerate(msgs):
            ch.log(dumps(m, option=opt), log_time=i * 50_000_000)
        w.close()

    def fox_dict():
        w, ch, _ctx = _fox(str(tmp / "fox.mcap"))
        for i, m in enumerate(plain):  # the SDK's encoder does not take numpy arrays
            ch.log(m, log_time=i * 50_000_000)
        w.close()

    return tuple(min(timeit.repeat(f, number=1, repeat=repeat)) / N * 1e6 for f in (ours, fox_bytes, fox_dict))


def _recovered(path: Path, tmp: Path) -> int:
    from cdprctl.runlog.recover import recover

    out = tmp / "rec.mcap"
    out.unlink(missing_ok=True)
    return recover(path, out).messages


def durability(tmp: Path) -> tuple[tuple[int, int], tuple[int, int]]:
    """(messages logged before a flush, messages recover rebuilt from the file as it was right then), both writers."""
    from cdprctl.runlog import RunLog

    k = 1234
    src, snap = tmp / "d-ours.mcap", tmp / "d-ours.snap.mcap"
    with RunLog(src, config_yaml="", flush_interval_s=None) as log:
        for i in range(3000):
            log.control.publish(i * 0.05, _control(i))
            if i == k - 1:
                log.flush()
                shutil.copyfile(src, snap)
    ours = (k, _recovered(snap, tmp))
    src, snap = tmp / "d-fox.mcap", tmp / "d-fox.snap.mcap"
    w, ch, _ctx = _fox(str(src))
    for i in range(3000):
        ch.log(orjson.dumps(_control(i), option=orjson.OPT_SERIALIZE_NUMPY), log_time=i * 50_000_000)
        if i == k - 1:
            w.flush()
            shutil.copyfile(src, snap)
    w.close()
    return ours, (k, _recovered(snap, tmp))


def reproducible(tmp: Path) -> tuple[bool, bool]:
    """Whether the same messages written twice give the same bytes: cdprctl, foxglove (log_time given)."""
    from cdprctl.runlog import RunLog

    out = []
    for name in ("ours", "fox"):
        files = []
        for k in range(2):
            p = tmp / f"r-{name}-{k}.mcap"
            if name == "ours":
                with RunLog(p, config_yaml="x: 1\n") as log:
                    for i in range(2000):
                        log.control.publish(i * 0.05, _control(i))
            else:
                w, ch, _ctx = _fox(str(p))
                for i in range(2000):
                    ch.log(orjson.dumps(_control(i), option=orjson.OPT_SERIALIZE_NUMPY), log_time=i * 50_000_000)
                w.close()
            files.append(p.read_bytes())
        out.append(files[0] == files[1])
    return out[0], out[1]


def main() -> None:
    """Run every measurement and print a table."""
    from importlib.metadata import version

    import foxglove  # noqa: F401 - fail early with ImportError when the SDK is missing

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        w_ours, w_fox = writer_only_us(args.repeat)
        p_ours, p_fox, p_fox_dict = whole_path_us(args.repeat, tmp)
        (k1, r1), (k2, r2) = durability(tmp)
        same_ours, same_fox = reproducible(tmp)
    res = {
        "foxglove_sdk": version("foxglove-sdk"),
        "writer_us_cdprctl": w_ours,
        "writer_us_foxglove": w_fox,
        "path_us_cdprctl": p_ours,
        "path_us_foxglove_orjson": p_fox,
        "path_us_foxglove_dict": p_fox_dict,
        "flushed_recovered_cdprctl": [k1, r1],
        "flushed_recovered_foxglove": [k2, r2],
        "reproducible_cdprctl": same_ours,
        "reproducible_foxglove": same_fox,
    }
    print(f"foxglove-sdk {res['foxglove_sdk']}, {N} control messages")
    rows = [
        ("writer only, cdprctl McapWriter", f"{w_ours:6.2f} µs/message"),
        ("writer only, foxglove Channel.log(bytes)", f"{w_fox:6.2f} µs/message  ({w_fox / w_ours:.2f} ×)"),
        ("dict to file, cdprctl topic", f"{p_ours:6.2f} µs/message"),
        ("dict to file, foxglove (orjson + log)", f"{p_fox:6.2f} µs/message  ({p_fox / p_ours:.2f} ×)"),
        ("dict to file, foxglove (SDK JSON)", f"{p_fox_dict:6.2f} µs/message  ({p_fox_dict / p_ours:.2f} ×)"),
        ("after a flush, recovered, cdprctl", f"{r1} of {k1}"),
        ("after a flush, recovered, foxglove", f"{r2} of {k2}"),
        ("same input twice, same bytes", f"cdprctl {same_ours}, foxglove {same_fox}"),
    ]
    for k, v in rows:
        print(f"  {k:44s} {v}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
