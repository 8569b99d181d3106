"""Judges the vcan suite's JUnit XML: prints the counts and fails on what pytest's exit code
alone lets through. Zero tests is always a failure; with --no-skips (CI) so is any skipped test,
since a skip there means the suite silently did not run on SocketCAN. Stdlib only.

Usage: python junit_verdict.py JUNIT.xml [--no-skips]
Exit: 0 acceptable, 1 not acceptable (reasons on stdout), 2 unreadable report.
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Outcome:
    tests: int = 0
    failed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def read_outcome(report: Path) -> Outcome:
    """Counts test cases in a pytest JUnit report (root <testsuites> or <testsuite>)."""
    root = ET.parse(report).getroot()
    outcome = Outcome()
    for case in root.iter("testcase"):
        outcome.tests += 1
        name = f"{case.get('classname', '?')}::{case.get('name', '?')}"
        if case.find("failure") is not None or case.find("error") is not None:
            outcome.failed.append(name)
        skip = case.find("skipped")
        if skip is not None:
            outcome.skipped.append(f"{name}: {skip.get('message', '')}")
    return outcome


def verdict(outcome: Outcome, no_skips: bool) -> list[str]:
    """Reasons the run is not acceptable; empty when it is."""
    reasons = []
    if outcome.tests == 0:
        reasons.append("the report holds zero tests")
    reasons += [f"failed: {name}" for name in outcome.failed]
    if no_skips:
        reasons += [f"skipped where the suite must run: {s}" for s in outcome.skipped]
    return reasons


def main(argv: list[str]) -> int:
    args = [a for a in argv[1:] if a != "--no-skips"]
    if len(args) != 1:
        print(f"usage: {argv[0]} JUNIT.xml [--no-skips]", file=sys.stderr)
        return 2
    try:
        outcome = read_outcome(Path(args[0]))
    except (OSError, ET.ParseError) as exc:
        print(f"junit: cannot read {args[0]}: {exc}")
        return 2
    print(
        f"junit: {outcome.tests} tests, {len(outcome.failed)} failed, "
        f"{len(outcome.skipped)} skipped"
    )
    reasons = verdict(outcome, no_skips="--no-skips" in argv[1:])
    for reason in reasons:
        print(f"FAIL: {reason}")
    return 1 if reasons else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
