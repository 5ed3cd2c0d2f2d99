#!/usr/bin/env python3
"""Writes experiments/results/legacy/README.md: the result files made before experiments/driver.py
existed, by the bash scripts experiments/*.sh (removed since), which carry no provenance stamp.

    python3 experiments/legacy_index.py          # rewrite the README
    python3 experiments/legacy_index.py --check  # exit 1 if the README is not what it would write

For each file: the commit that added it under experiments/results/ (`git log --diff-filter=A`),
the last commit that changed it there if that is another one, and the experiments of
experiments/runs.toml whose evaluation writes its label today, matched by label: every `eval` and
`runtime_eval` label template of an experiment, its `foreach` values filled in, its `vars`
expanded, its parameters and task budget free. A match says which entry writes that file now, not
that it would write the same numbers. Python 3.11 standard library only.
"""
import argparse
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from driver import bindings  # noqa: E402  (the driver's foreach rule, one definition)

ROOT = Path(__file__).resolve().parent.parent
LEGACY = ROOT / "experiments" / "results" / "legacy"
README = LEGACY / "README.md"

HEADER = """\
# Legacy results: no provenance stamp

These result files were made before `experiments/driver.py` existed (it came in commit 65e90aa,
2026-12-17), by the bash scripts `experiments/*.sh` (`experiments/common.sh`'s `evaluate_as`:
`metaview-train eval ... --json > experiments/results/LABEL.json`) and, for the few in the notes,
by evaluations no script spells out, or renamed afterwards. The scripts were removed once every
experiment was in `experiments/runs.toml`. These files carry no `provenance` object: their git
revision, the run's config hash and the exact command were never recorded, and none is made up
here. The commit that added a file is the nearest record of when it was made. Regenerating them
is not needed; running the experiment named below writes a stamped file of the same label in
`experiments/results/` ("none": no entry writes that label today).

`python3 experiments/legacy_index.py` writes this file from `git log` and `experiments/runs.toml`.
"Last changed" is the last commit that changed the file under `experiments/results/`, where that
is not the one that added it (its experiment was run again). The experiment column matches the
file's label against every label an experiment's `eval` and `runtime_eval` steps write, with
`--tasks` and `--param` where the label fixes them; a match says which entry writes that file
now, not that it would give the same numbers.

| file | added in | last changed | experiment that now writes this label |
|---|---|---|---|
"""


def git(*args, found_nothing_ok=False):
    proc = subprocess.run(["git", "--no-optional-locks", *args], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode == 1 and found_nothing_ok:  # git grep: no match
        return []
    if proc.returncode != 0:
        raise SystemExit(f"git {' '.join(args)}: {proc.stderr.strip()}")
    return proc.stdout.split()


# ---------------------------------------------------------------- label templates as regular expressions

def labels(steps, env):
    """(label template, bindings) for every eval and runtime_eval of the steps, foreach values bound."""
    for step in steps:
        for b in bindings(step.get("foreach")):
            e = env | b
            for kind in ("eval", "runtime_eval"):
                if kind in step:
                    items = step[kind] if isinstance(step[kind], list) else [step[kind]]
                    for item in items:
                        yield item.get("label", item.get("run")), e
            if "do" in step:
                yield from labels(step["do"], e)


class Pattern:
    """A label template as a regular expression; free names (parameters, tasks) become groups."""

    def __init__(self, template, bound, exp):
        self.exp, self.groups = exp, {}
        self.regex = re.compile(self.convert(template, bound, exp.get("vars", {}), 0) + r"\Z")

    def group(self, name, body):
        g = f"g{len(self.groups)}"
        self.groups[g] = name
        return f"(?P<{g}>{body})"

    def convert(self, text, bound, variables, depth):
        if depth > 10:
            raise ValueError(f"vars nest too deep: {text!r}")
        out, pos = [], 0
        for m in re.finditer(r"\{([^{}]+)\}", text):
            out.append(re.escape(text[pos:m.start()]))
            pos = m.end()
            inner = m.group(1).strip()
            if inner in bound:
                out.append(re.escape(bound[inner]))
            elif inner in variables:
                v = variables[inner]
                if isinstance(v, dict):  # { if, then, else }: either branch
                    branches = [self.convert(v.get(k, ""), bound, variables, depth + 1) for k in ("then", "else")]
                    out.append("(?:" + "|".join(branches) + ")")
                else:
                    out.append(self.convert(v, bound, variables, depth + 1))
            elif inner == "tasks":
                out.append(self.group("tasks", r"[0-9]+"))
            elif re.fullmatch(r"tasks\s*/\s*[0-9]+", inner):  # {tasks/1000}
                out.append(self.group(inner.replace(" ", ""), r"[0-9]+"))
            elif inner in self.exp.get("params", {}):
                out.append(self.group(inner, r".+?"))
            else:
                out.append(r".+?")
        out.append(re.escape(text[pos:]))
        return "".join(out)

    def match(self, label):
        m = self.regex.match(label)
        if not m:
            return None
        found = {}
        for g, name in self.groups.items():
            if m.group(g) is None:
                continue
            if name.startswith("tasks/"):
                name, value = "tasks", str(int(m.group(g)) * int(name.split("/")[1]))
            else:
                value = m.group(g)
            if found.setdefault(name, value) != value:
                return None
        return found


def patterns(config):
    out = []
    for name, exp in config["experiments"].items():
        for template, bound in labels(exp.get("steps", []), {"data": config["settings"]["data"]}):
            out.append((name, exp, Pattern(template, bound, exp)))
    return out


def command(name, exp, found):
    """The driver command for an experiment, with the tasks and parameters the label fixes."""
    parts = [name]
    if "tasks" in found and str(found["tasks"]) != str(exp.get("tasks")):
        parts.append(f"--tasks {found['tasks']}")
    defaults = {k: str(v) for k, v in exp.get("params", {}).items()}
    for k in defaults:
        if k in found and found[k] != defaults[k]:
            parts.append(f"--param {k}={found[k]}")
    return "`" + " ".join(parts) + "`"


def experiments_for(label, pats):
    """The experiments whose labels match; a template with fewer free names wins (the prior sweep's
    `{net}-prior{prior}-val-vs-largest`, prior bound, over `{net}-prior{prior}-vs-largest`, prior free)."""
    matches = []
    for name, exp, pat in pats:
        found = pat.match(label)
        if found is not None:
            matches.append((len(pat.groups), command(name, exp, found)))
    if not matches:
        return "none"
    fewest = min(n for n, _ in matches)
    return ", ".join(dict.fromkeys(c for n, c in matches if n == fewest))


# ---------------------------------------------------------------- the table

def notes_for(path, original, first, writer):
    """Renames (the file's first name and commit), and for a label no experiment writes, which
    script of the commit that added it names the label, and the run the JSON says it evaluated."""
    notes = []
    if first != "?":  # renamed in that commit: the same bytes under another name removed there
        status = git("diff-tree", "-r", "--no-commit-id", "-M100%", "--name-status", f"{first}^", first, "--",
                     "experiments/results/")
        for i, word in enumerate(status):
            if word.startswith("R") and i + 2 < len(status) and status[i + 2] == original:
                before = git("log", "--diff-filter=A", "--format=%h", "--", status[i + 1])
                notes.append(f"renamed at {first} from `{Path(status[i + 1]).name}`"
                             + (f", which {before[0]} added" if before else ""))
    if writer == "none":
        scripts = git("grep", "-l", "-F", path.stem, first, "--", "experiments/*.sh", "models/*.sh",
                      found_nothing_ok=True) if first != "?" else []
        named = ", ".join(f"`{x.split(':', 1)[1]}`" for x in scripts)
        notes.append(f"{named} at {first} spells this label out; no entry of runs.toml writes it today" if named
                     else f"no `experiments/*.sh` or `models/*.sh` at {first} spells this label out")
        try:
            run = json.loads(path.read_text()).get("run")
        except (OSError, ValueError):
            run = None
        if run:
            notes.append(f"it evaluated `{run}`")
    return notes


def table():
    with open(ROOT / "experiments" / "runs.toml", "rb") as f:
        pats = patterns(tomllib.load(f))
    rows, notes = [], []
    for path in sorted(LEGACY.glob("*.json")):
        original = f"experiments/results/{path.name}"
        added = git("log", "--diff-filter=A", "--format=%h", "--", original)
        last = git("log", "-1", "--diff-filter=AM", "--format=%h", "--", original)
        first = added[0] if added else "?"
        changed = last[0] if last and last[0] != first else ""
        writer = experiments_for(path.stem, pats)
        rows.append(f"| [{path.name}]({path.name}) | {first} | {changed} | {writer} |")
        found = notes_for(path, original, first, writer)
        if found:
            notes.append(f"- `{path.name}`: " + "; ".join(found) + ".")
    text = HEADER + "\n".join(rows) + "\n"
    if notes:
        text += "\n## Notes\n\n" + "\n".join(notes) + "\n"
    return text


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the README is out of date")
    args = ap.parse_args()
    text = table()
    if args.check:
        if not README.is_file() or README.read_text() != text:
            print(f"{README.relative_to(ROOT)}: out of date (python3 experiments/legacy_index.py)")
            return 1
        return 0
    README.write_text(text)
    print(f"wrote {README.relative_to(ROOT)}: {text.count(chr(10) + '| [')} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
