"""A stand-in for `python -m drills` in the drill host's tests: the same command line, the same
progress lines (drills/_results.py), report files, and drills that misbehave on purpose.

`list --json` prints the library; `run ... -- FILES` prints run-start, per drill drill-start,
its steps and drill-end, then run-end, and writes index.html, report.json, junit.xml and the
argv it got (argv.json) into --report. Drills: "estop-mid-cycle" passes, "failing" fails,
"slow" waits for a signal (then ends its run as cancelled), "noisy" prints an oversized line,
a line that is not JSON and thousands of steps.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

FOLDER = "/opt/standin/drills/library"
LIBRARY = [
    {
        "name": "estop-mid-cycle",
        "file": f"{FOLDER}/estop-mid-cycle.toml",
        "description": "An e-stop while a job runs: safety NOT OK, the job Interrupted.",
    },
    {"name": "failing", "file": f"{FOLDER}/failing.toml", "description": "A step fails."},
    {"name": "slow", "file": f"{FOLDER}/slow.toml", "description": "Waits until it is stopped."},
    {"name": "noisy", "file": f"{FOLDER}/noisy.toml", "description": "Prints too much."},
]
NAME_OF = {drill["file"]: drill["name"] for drill in LIBRARY}
NOISY_STEPS = 6_000


def emit(event: dict[str, object]) -> None:
    print(json.dumps(event), flush=True)


def step(drill: str, index: int, outcome: str, reaction_ms: float | None = None) -> None:
    emit(
        {
            "event": "step",
            "drill": drill,
            "index": index,
            "kind": "expect.safety" if reaction_ms is not None else "inject",
            "summary": f"step {index}",
            "outcome": outcome,
            "reaction_ms": reaction_ms,
            "limit_ms": 1000 if reaction_ms is not None else None,
            "message": "",
        }
    )


def run(args: argparse.Namespace) -> int:
    report = Path(args.report)
    report.mkdir(parents=True)
    (report / "argv.json").write_text(json.dumps(sys.argv[1:]))
    cancelled = False

    def on_term(_signum: int, _frame: object) -> None:
        nonlocal cancelled
        cancelled = True

    signal.signal(signal.SIGINT, on_term)
    names = [NAME_OF[path] for path in args.paths]
    emit({"event": "run-start", "drills": names, "cell": {"url": args.cell}})
    passed = True
    for name in names:
        emit({"event": "drill-start", "drill": name, "steps": 2})
        outcome = "passed"
        if name == "slow":
            step(name, 0, "done")
            while not cancelled:
                time.sleep(0.01)
            outcome = "error"
        elif name == "noisy":
            print(json.dumps({"event": "step", "summary": "x" * 200_000}), flush=True)
            print("a traceback, not JSON", flush=True)
            for index in range(NOISY_STEPS):
                step(name, index, "passed", 1.0)
        else:
            step(name, 0, "done")
            time.sleep(0.05)
            outcome = "failed" if name == "failing" else "passed"
            step(name, 1, outcome, 42.5)
        emit({"event": "drill-end", "drill": name, "outcome": outcome, "duration_ms": 60.0})
        passed = passed and outcome == "passed"
        if cancelled:
            break
    (report / "index.html").write_text("<!doctype html><style>p{color:grey}</style><p>report</p>")
    (report / "report.json").write_text(json.dumps({"passed": passed}))
    (report / "junit.xml").write_text("<testsuites/>")
    emit({"event": "run-end", "passed": passed, "report": str(report)})
    return 130 if cancelled else (0 if passed else 1)


def main() -> int:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    listing = sub.add_parser("list")
    listing.add_argument("--json", action="store_true")
    running = sub.add_parser("run")
    running.add_argument("--cell", required=True)
    running.add_argument("--state-dir", required=True)
    running.add_argument("--report", required=True)
    running.add_argument("--progress", choices=["json"], required=True)
    running.add_argument("paths", nargs="+")
    args = parser.parse_args()
    if args.command == "list":
        print(json.dumps(LIBRARY))
        return 0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
