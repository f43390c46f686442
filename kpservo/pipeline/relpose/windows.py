"""The real RGB-D windows the relative-pose checks run on, and their JSON report.

The windows lie beside the checkout (``../shared/data``, never copied in: non-commercial
licence); the acceptance and table scripts (``scripts/check_*.py``) default to the three
redkitchen windows and refuse, by name, folders that are not there.
"""

from __future__ import annotations

import datetime
import json
import platform
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
SHARED_DATA = REPO.parent / "shared" / "data"
# The three windows of the same kitchen that every relative-pose change is judged on.
REDKITCHEN_WINDOWS = ("redkitchen-300-349", "redkitchen-600-649", "redkitchen-900-949")
DEFAULT_FOLDERS = [SHARED_DATA / name for name in REDKITCHEN_WINDOWS]


def existing_folders(folders: list[Path] | None) -> list[Path] | None:
    """The folders asked for (default: the three redkitchen windows), or None, with a message
    on stderr, if any of them is missing."""
    folders = folders or DEFAULT_FOLDERS
    missing = [str(f) for f in folders if not f.is_dir()]
    if missing:
        print(f"folder(s) not found: {', '.join(missing)}", file=sys.stderr)
        return None
    return folders


def write_report(path: Path, what: str, rows: list[dict]) -> None:
    """One JSON: what it measures, the command, date and machine, and a row per folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    out = {
        "what": what,
        "command": "python " + " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "date": datetime.date.today().isoformat(),
        "machine": {"processor": platform.processor(), "machine": platform.machine()},
        "folders": rows,
    }
    path.write_text(json.dumps(out, indent=2))
