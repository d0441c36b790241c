"""What the pass/fail load tests (chaos, soak) share: one check line each, the options that
keep their figures, and the exit code ``--check`` asks for."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from clients.report import write_json


def check(name: str, ok: bool, detail: str) -> dict:
    return {"name": name, "ok": bool(ok), "detail": detail}


def add_report_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--check", action="store_true", help="exit 1 unless every check passes")
    parser.add_argument("--logs", type=Path, help="keep the servers' logs here (default: a temporary directory)")


def conclude(result: dict, args: argparse.Namespace, print_summary: Callable[[dict], None]) -> int:
    """Judge ``result["checks"]``, print, keep the JSON; the exit code (1 only with ``--check``)."""
    result["ok"] = all(c["ok"] for c in result["checks"])
    print_summary(result)
    for c in result["checks"]:
        print(f"{'ok  ' if c['ok'] else 'FAIL'} {c['name']}: {c['detail']}")
    if args.json:
        write_json(args.json, result)
    return 0 if result["ok"] or not args.check else 1
