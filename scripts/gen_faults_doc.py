"""Write docs/faults.md from cellctl.faults.CATALOGUE (run after adding a fault code)."""

from __future__ import annotations

from pathlib import Path

from cellctl.faults import catalogue_markdown

OUT = Path(__file__).resolve().parent.parent / "docs" / "faults.md"

if __name__ == "__main__":
    OUT.write_text(catalogue_markdown(), encoding="utf-8")
    print(f"wrote {OUT}")
