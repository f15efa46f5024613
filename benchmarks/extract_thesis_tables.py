"""Extract Appendix A of the reference thesis into cellctl/reference/thesis_appendix_a.json.

Run once when the thesis text changes:
    python benchmarks/extract_thesis_tables.py ../shared/reference/thesis-visual-feedback-large-scale-am.txt

Keeps, per table, each row's real and estimated width and height (metres in the thesis,
millimetres here) and the thesis's own width/height error percentages, so that the demo and
the benchmark can print the thesis's figures beside ours without the thesis file at hand.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parent.parent / "cellctl" / "reference" / "thesis_appendix_a.json"

CASES = {
    "A.1": ("straight", 0.5, False, "both"), "A.2": ("offset", 0.5, False, "both"),
    "A.3": ("width", 0.5, False, "both"), "A.4": ("straight", 0.5, True, "sobel"),
    "A.5": ("straight", 0.5, True, "prewitt"), "A.6": ("offset", 0.5, True, "sobel"),
    "A.7": ("offset", 0.5, True, "prewitt"), "A.8": ("width", 0.5, True, "sobel"),
    "A.9": ("width", 0.5, True, "prewitt"), "A.10": ("offset", 0.25, True, "sobel"),
    "A.11": ("offset", 0.25, True, "prewitt"), "A.12": ("width", 0.25, True, "sobel"),
    "A.13": ("width", 0.25, True, "prewitt"),
}


def _num(cell: str) -> float | None:
    cell = cell.replace("$", "").replace("\\%", "").replace("%", "").replace("{", "").replace("}", "")
    cell = re.sub(r"\^", "", cell).strip()
    try:
        return float(cell)
    except ValueError:
        return None


def _col(cols: dict[str, int], label: str, table: str) -> int:
    for h, k in cols.items():
        if label.lower() in h.replace(" ", "").lower():
            return k
    raise KeyError(f"{table}: no column {label!r} in {list(cols)}")


def extract(text: str) -> dict:
    tables: dict[str, dict] = {}
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"Table (A\.\d+): (.*)", lines[i])
        if not m:
            i += 1
            continue
        name, caption = m.group(1), m.group(2).strip()
        j = i + 1
        while j < len(lines) and not lines[j].startswith("|"):
            j += 1
        header = [c.strip() for c in lines[j].strip().strip("|").split("|")]
        cols = {h: k for k, h in enumerate(header)}

        c_rw, c_ew = _col(cols, "RealWidth", name), _col(cols, "EstWidth", name)
        c_rh, c_eh = _col(cols, "RealHeight", name), _col(cols, "EstHeight", name)
        c_we = _col(cols, "WidthError", name)
        rows = []
        j += 2
        while j < len(lines) and lines[j].startswith("|"):
            cells = [c.strip() for c in lines[j].strip().strip("|").split("|")]
            vals = [_num(c) for c in cells]
            if len(vals) > c_we and vals[c_rw] is not None and vals[c_ew] is not None:
                rows.append({
                    "real_width_mm": round(vals[c_rw] * 1000, 4),
                    "est_width_mm": round(vals[c_ew] * 1000, 4),
                    "real_height_mm": round(vals[c_rh] * 1000, 4),
                    "est_height_mm": round(vals[c_eh] * 1000, 4) if vals[c_eh] is not None else None,
                    "width_error_pct": vals[c_we],
                })
            j += 1
        case, spacing, noisy, kernel = CASES[name]
        tables[name] = {"caption": caption, "case": case, "spacing_mm": spacing, "noisy": noisy,
                        "kernel": kernel, "rows": rows}
        i = j
    return tables


def main() -> int:
    src = Path(sys.argv[1] if len(sys.argv) > 1 else
               "../shared/reference/thesis-visual-feedback-large-scale-am.txt")
    tables = extract(src.read_text(encoding="utf-8"))
    OUT.write_text(json.dumps({"source": "Sandnes 2018, NTNU, Appendix A", "tables": tables},
                              indent=1) + "\n", encoding="utf-8")
    for name, t in tables.items():
        print(name, t["case"], t["spacing_mm"], t["kernel"], len(t["rows"]), "rows")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
