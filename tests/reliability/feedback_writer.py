"""One writer process of the durability test (run as a script, not collected by pytest).

    python feedback_writer.py --ports 8001,8002 --writer 3 --seconds 60 --max-ops 400 \
        --n-cutters 41 --stop-file STOP --out f

Until ``--stop-file`` appears, or the time or the operation count runs out, it asks
``POST /recommend`` for a plan and records ``POST /feedback`` on it, round-robin over the
servers. Every acknowledged write (200 for a recommendation, 201 for feedback, or the 409 that
names this writer's own earlier try of it) is appended to
``--out`` as one JSON line at once, so what the test later looks for in the database is exactly
what a client was told was stored.
Refused connections and timeouts (the server being killed) are counted and retried on the next
server after a short pause; any other answer is an error and ends the process with status 1.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import httpx


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ports", required=True)
    parser.add_argument("--writer", type=int, required=True)
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--max-ops", type=int, required=True)
    parser.add_argument("--n-cutters", type=int, required=True)
    parser.add_argument("--stop-file", required=True)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    ports = [int(p) for p in args.ports.split(",")]
    stop_file = Path(args.stop_file)
    rng = random.Random(args.writer)
    deadline = time.monotonic() + args.seconds
    transport_errors = 0
    unexpected: list[str] = []
    done = 0
    turn = args.writer
    with open(args.out, "a", encoding="utf-8") as out, httpx.Client(timeout=5.0) as client:

        def post(path: str, body: dict) -> tuple[int, dict] | None:
            nonlocal transport_errors, turn
            port = ports[turn % len(ports)]
            turn += 1
            try:
                reply = client.post(f"http://127.0.0.1:{port}{path}", json=body)
            except httpx.TransportError:
                transport_errors += 1
                time.sleep(0.05)
                return None
            return reply.status_code, (reply.json() if reply.content else {})

        def ack(**fields: object) -> None:
            out.write(json.dumps({**fields, "t": time.time()}) + "\n")
            out.flush()

        while done < args.max_ops and time.monotonic() < deadline and not stop_file.exists():
            life = [round(rng.uniform(0.05, 1.0), 4) for _ in range(args.n_cutters)]
            answer = post("/recommend", {"cutter_life": life, "tbm_id": f"W{args.writer}"})
            if answer is None:
                continue
            status, body = answer
            if status != 200:
                unexpected.append(f"POST /recommend {status}: {body}")
                break
            rec_id = body["recommendation_id"]
            ack(kind="recommendation", id=rec_id, cutter_life=life)
            comment = f"writer {args.writer} op {done}"
            feedback = {"recommendation_id": rec_id, "decision": "accepted", "comment": comment}
            # The plan was acknowledged; its feedback is retried until a server takes it.
            while time.monotonic() < deadline + 30:
                answer = post("/feedback", feedback)
                if answer is not None:
                    break
            if answer is None:
                unexpected.append("POST /feedback: no server answered for 30 s")
                break
            status, body = answer
            if status == 409 and body.get("current", {}).get("comment") == comment:
                # One decision per recommendation: an earlier try was stored (its server was
                # killed before it answered), and the 409 names it.
                body = body["current"]
            elif status != 201:
                unexpected.append(f"POST /feedback {status}: {body}")
                break
            ack(kind="feedback", id=body["id"], recommendation_id=rec_id, comment=comment)
            done += 1
        summary = {"kind": "summary", "ops": done, "transport_errors": transport_errors}
        out.write(json.dumps({**summary, "unexpected": unexpected}) + "\n")
    for line in unexpected:
        print(line, file=sys.stderr)
    return 1 if unexpected else 0


if __name__ == "__main__":
    raise SystemExit(main())
