"""Subscribe to a run's live points stream (``[output] publish`` / ``reconstruct --publish``).

Prints one line per frame, or records the frames into a reconstruction CSV (`--out`), until the
run's end message (or `--timeout-s` of silence); then says how many frames arrived and how many
the publisher or this subscriber lost (gaps in the sequence numbers).

    python scripts/subscribe.py tcp://127.0.0.1:7200
    python scripts/subscribe.py tcp://127.0.0.1:7200 --out live.csv
    python scripts/subscribe.py tcp://mocap-host:7200 --server-key keys/publisher.key \\
        --secret-key keys/viewer.key_secret

Exit status: 0 after an end message, 1 on a bad message or option, 2 when the stream fell
silent before its end.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import zmq

from distmocap.errors import DistmocapError
from distmocap.io import live
from distmocap.io.recon import ReconFrame, ReconWriter
from distmocap.runtime.keys import load_public, load_secret


def subscribe(endpoint, on_frame, timeout_s=30.0, server_key=None, secret_key=None,
              ready=None) -> dict:
    """Receive frames until the end message; returns the end message's counts and this side's.

    `on_frame(msg)` is called for every frame message (`live.decode`'s dict). `ready()`, when
    given, is called once the socket is connected and subscribed.
    """
    ctx = zmq.Context()
    sock = ctx.socket(zmq.SUB)
    sock.linger = 0
    if server_key is not None:
        load_secret(secret_key, "--secret-key").client(sock, load_public(server_key,
                                                                         "--server-key"))
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.connect(endpoint)
    if ready is not None:
        ready()
    received, gaps, last_seq, end = 0, 0, None, None
    try:
        while end is None:
            if not sock.poll(int(timeout_s * 1000)):
                break
            msg = live.decode(sock.recv(), endpoint)
            if last_seq is not None and msg["seq"] > last_seq + 1:
                gaps += msg["seq"] - last_seq - 1
            last_seq = msg["seq"]
            if msg["kind"] == "end":
                end = msg
            else:
                received += 1
                on_frame(msg)
    finally:
        sock.close()
        ctx.term()
    return {"received": received, "missed_here": gaps, "ended": end is not None,
            "sent": end["frames"] if end else None, "dropped": end["dropped"] if end else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("endpoint", help="the publisher's endpoint, e.g. tcp://127.0.0.1:7200")
    ap.add_argument("--out", help="record the frames into this reconstruction CSV")
    ap.add_argument("--timeout-s", type=float, default=30.0,
                    help="give up after this long without a message (default 30)")
    ap.add_argument("--server-key", help="the publisher's public key (.key): CURVE")
    ap.add_argument("--secret-key", help="this subscriber's key pair (.key_secret): CURVE")
    args = ap.parse_args(argv)
    if (args.server_key is None) != (args.secret_key is None):
        print("subscribe: --server-key and --secret-key go together", file=sys.stderr)
        return 1
    writer = None
    try:
        if args.out:
            writer = ReconWriter(args.out, with_cameras=True, with_tracks=True)

        def on_frame(msg):
            n = len(msg["points"])
            if writer is not None:
                track = np.asarray(msg.get("track", [-1] * n), dtype=np.int64)
                writer.write(ReconFrame(msg["frame"], msg["points"],
                                        np.asarray(msg["n_rays"], dtype=np.int64),
                                        msg["residual_px"], tuple(map(tuple, msg["cameras"])),
                                        track))
            else:
                print(f"frame {msg['frame']:6d}  t {msg['time_s']:9.3f} s  {n:5d} points")

        counts = subscribe(args.endpoint, on_frame, args.timeout_s, args.server_key,
                           args.secret_key)
        if writer is not None:
            writer.close()
            writer = None
    except DistmocapError as exc:
        print(f"subscribe: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("subscribe: interrupted", file=sys.stderr)
        return 130
    finally:
        if writer is not None:
            writer.abort()
    if not counts["ended"]:
        print(f"subscribe: {counts['received']} frames, then {args.timeout_s:g} s of silence "
              "(no end message)", file=sys.stderr)
        return 2
    print(f"subscribe: {counts['received']} frames received of {counts['sent']} sent "
          f"({counts['dropped']} dropped by the publisher, {counts['missed_here']} missed "
          "here)" + (f"; wrote {args.out}" if args.out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
