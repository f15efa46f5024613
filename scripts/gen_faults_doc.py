"""Write docs/faults.md from cellctl.faults.CATALOGUE (run after adding a fault code)."""

from __future__ import annotations

import sys
from pathlib import Path

from _generated import write_or_check

from cellctl.faults import catalogue_markdown

OUT = Path(__file__).resolve().parent.parent / "docs" / "faults.md"

if __name__ == "__main__":
    sys.exit(write_or_check(__doc__.splitlines()[0], OUT, catalogue_markdown, "gen_faults_doc.py"))
