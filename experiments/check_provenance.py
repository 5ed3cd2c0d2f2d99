#!/usr/bin/env python3
"""CI check: every result the driver keeps is stamped, and every experiment runs through the driver.

    python3 experiments/check_provenance.py

Prints one line per problem and exits 1 if
  - an experiments/results/*.json (not legacy/) lacks a "provenance" object with the four keys
    experiments/driver.py writes (git_revision, config_hash, experiment, command);
  - docs/RESULTS.md cites a result file (experiments/results/..., with {a,b} and * expanded)
    that does not exist, or one outside experiments/results/legacy/ that lacks that object;
  - a .sh file exists anywhere under experiments/.
Python 3.11 standard library only; reads each result once.
"""
import json
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
RESULTS = EXPERIMENTS / "results"
LEGACY = RESULTS / "legacy"
CITING = ROOT / "docs" / "RESULTS.md"
KEYS = ("git_revision", "config_hash", "experiment", "command")
CITATION = re.compile(r"experiments/results/[A-Za-z0-9_.,{}*?/+-]*?\.json")


def stamp_problem(path):
    """None if the file holds a JSON object with a complete provenance object, else what is wrong."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return f"not readable as JSON ({e.__class__.__name__})"
    if not isinstance(data, dict):
        return "not a JSON object"
    prov = data.get("provenance")
    if not isinstance(prov, dict):
        return "no provenance object"
    missing = [k for k in KEYS if k not in prov]
    if missing:
        return "provenance lacks " + ", ".join(missing)
    if not (isinstance(prov["git_revision"], str) and prov["git_revision"]):
        return "provenance.git_revision is not a non-empty string"
    if not (prov["config_hash"] is None or isinstance(prov["config_hash"], str)):
        return "provenance.config_hash is neither a string nor null"
    if not (isinstance(prov["experiment"], str) and prov["experiment"]):
        return "provenance.experiment is not a non-empty string"
    if not (isinstance(prov["command"], list) and prov["command"] and all(isinstance(a, str) for a in prov["command"])):
        return "provenance.command is not a non-empty list of strings"
    return None


def expand_braces(text):
    """a{b,c}d{,e} -> abd, abde, acd, acde (as the shell does)."""
    depth, start = 0, None
    for i, ch in enumerate(text):
        if ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}" and depth:
            depth -= 1
            if depth == 0:
                inner, parts, level, last = text[start + 1:i], [], 0, 0
                for j, c in enumerate(inner):
                    level += (c == "{") - (c == "}")
                    if c == "," and level == 0:
                        parts.append(inner[last:j])
                        last = j + 1
                parts.append(inner[last:])
                head, tail = text[:start], text[i + 1:]
                return [x for part in parts for x in expand_braces(head + part + tail)]
    return [text]


def cited_files(problems):
    """(path relative to ROOT, line number) for every result file docs/RESULTS.md cites."""
    out = []
    try:
        lines = CITING.read_text().splitlines()
    except OSError as e:
        problems.append(f"{CITING.relative_to(ROOT)}: not readable ({e.strerror})")
        return out
    for number, line in enumerate(lines, 1):
        for m in CITATION.finditer(line):
            for name in expand_braces(m.group(0)):
                if any(c in name for c in "*?["):
                    matches = sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob(name))
                    if not matches:
                        problems.append(f"docs/RESULTS.md:{number}: cites {name}, which matches no file")
                    out += [(p, number) for p in matches]
                else:
                    out.append((name, number))
    return out


def main():
    problems = []
    stamped = {}
    for path in sorted(RESULTS.glob("*.json")):
        why = stamp_problem(path)
        stamped[path.relative_to(ROOT).as_posix()] = why
        if why:
            problems.append(f"{path.relative_to(ROOT)}: {why} (run it through experiments/driver.py, "
                            "or move it to experiments/results/legacy/ with a line in its README)")
    citations = cited_files(problems)
    for name, number in citations:
        path = ROOT / name
        if not path.is_file():
            problems.append(f"docs/RESULTS.md:{number}: cites {name}, which does not exist")
        elif name not in stamped and not path.resolve().is_relative_to(LEGACY.resolve()):
            # (files directly in experiments/results/ are checked above, cited or not)
            why = stamp_problem(path)
            if why:
                problems.append(f"docs/RESULTS.md:{number}: cites {name}: {why}")
    for folder, dirs, files in os.walk(EXPERIMENTS):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".sh"):
                rel = (Path(folder) / f).relative_to(ROOT)
                problems.append(f"{rel}: a shell script in experiments/ (declare it in experiments/runs.toml)")
    for p in problems:
        print(p)
    if problems:
        return 1
    print(f"check_provenance: {len(stamped)} results stamped, {len(citations)} cited files in docs/RESULTS.md "
          "present (stamped outside legacy/), no .sh in experiments/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
