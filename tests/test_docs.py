"""The user-facing documentation and configurations: no private paths, no project history.

README.md is a user's guide (at most 450 lines); docs/*.md, benches/README.md and
configs/*.toml describe the project as it is. None of them may point at the development
machine's data folder (``../shared``), refer to issue numbers or work sessions, or date runs
as history. The shipped configuration for the real Nordland frames names no data folder of
its own and says so in one line when none is given.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from ganloc.exceptions import ParameterError
from ganloc.pipeline.config import load_config

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
NORDLAND_64X32 = ROOT / "configs" / "nordland-64x32.toml"

#: Every file a user reads.
DOCS = [README, ROOT / "benches" / "README.md", *sorted((ROOT / "docs").glob("*.md")),
        *sorted((ROOT / "configs").glob("*.toml"))]

#: name -> pattern of wording that does not belong in them.
FORBIDDEN = {
    "a private data path": re.compile(r"\.\./shared"),
    "an issue number": re.compile(r"\bissues? \d+", re.IGNORECASE),
    "an issue reference": re.compile(r"(?<![\w&/])#\d+\b"),
    "the issue's wording": re.compile(r"\bthe issue'?s?\b", re.IGNORECASE),
    "a session": re.compile(r"\bsessions? \d+|\b(this|that|earlier|previous|next|last) "
                            r"sessions?\b", re.IGNORECASE),
    "a machine history": re.compile(r"\bthis VM\b|\bthe VM of\b", re.IGNORECASE),
    # a run's date (RobotCar's run folders, 2015-02-10-11-58-05, are data names)
    "a date": re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b(?!-\d)"),
}


def test_the_documents_exist() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in DOCS}
    assert {"README.md", "benches/README.md", "docs/results.md",
            "configs/nordland-64x32.toml"} <= names


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_private_paths_or_project_history(path: Path) -> None:
    found = [f"{path.name}:{n}: {what}: {m.group(0)!r}"
             for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
             for what, rx in FORBIDDEN.items() for m in rx.finditer(line)]
    assert not found, "\n".join(found)


def test_forbidden_patterns_catch_what_they_name() -> None:
    """Each pattern finds its example and leaves the near misses alone."""
    hits = {
        "a private data path": "see ../shared/data/nordland-64x32",
        "an issue number": "as issue 12 asked",
        "an issue reference": "fixed in #23",
        "the issue's wording": "the issue's 3x target: met",
        "a session": "rerun in session 7",
        "a machine history": "2 cores of this VM",
        "a date": "measured 2026-12-20",
    }
    for what, text in hits.items():
        assert FORBIDDEN[what].search(text), what
    misses = ["RobotCar run 2015-02-10-11-58-05", "[Errors](#errors)", "&#8203;",
              "a shared filesystem", "sessions of training"]
    for text in misses:
        assert not any(rx.search(text) for rx in FORBIDDEN.values()), text


def test_readme_is_a_short_users_guide() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 450, f"README.md has {len(lines)} lines (at most 450)"
    # the first two commands: the demo and the test suite (CI runs the second verbatim)
    commands = [ln for ln in lines if ln.startswith("pip install")]
    assert commands[:2] == ['pip install . && ganloc demo',
                            'pip install ".[test]" && cargo test && python -m pytest']
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert commands[1] in ci.splitlines()


def _anchors(doc: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings (lower case, punctuation dropped)."""
    heads = re.findall(r"^#+ (.+)$", doc.read_text(encoding="utf-8"), re.MULTILINE)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


def test_relative_links_resolve() -> None:
    """Every relative link of README.md and docs/*.md names a file (and heading) that exists."""
    link = re.compile(r"\]\(([^)#:\s]*)(?:#([^)\s]*))?\)")
    for doc in [README, ROOT / "benches" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target, anchor in link.findall(doc.read_text(encoding="utf-8")):
            path = doc.parent / target if target else doc
            assert path.exists(), f"{doc.name}: {target}"
            if anchor and path.suffix == ".md":
                assert anchor in _anchors(path), f"{doc.name}: {target}#{anchor}"


def test_nordland_config_needs_a_data_root() -> None:
    with pytest.raises(ParameterError) as e:
        load_config(NORDLAND_64X32)
    msg = str(e.value)
    assert msg.startswith("data.root: ") and "nordland-64x32.toml" in msg
    assert "--set data.root=PATH" in msg and "\n" not in msg
    cfg = load_config(NORDLAND_64X32, overrides=({"data": {"root": "/data/frames"}},))
    assert cfg["data"]["root"] == "/data/frames" and cfg["data"]["kind"] == "nordland"


def test_a_file_that_names_no_dataset_needs_no_root(tmp_path: Path) -> None:
    for text in ("", "[data]\nkind = \"synthetic\"\n", "[gan]\nweights = \"bundled\"\n"):
        f = tmp_path / "c.toml"
        f.write_text(text)
        assert load_config(f)["data"]["root"] == ""
    f.write_text("[data]\nkind = \"folder\"\nroot = \"\"\n")
    with pytest.raises(ParameterError, match=r"data\.root: .*c\.toml needs the folder"):
        load_config(f)


def test_cli_reports_the_missing_root_in_one_line() -> None:
    r = subprocess.run([sys.executable, "-m", "ganloc", "config", "show", "--config",
                        str(NORDLAND_64X32)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1
    assert r.stderr.startswith("ganloc: error: data.root: ")
    assert "--set data.root=PATH" in r.stderr
