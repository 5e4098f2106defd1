"""Run the Python examples of the documentation pages (docs/*.md): the ```python blocks of
each page in order, in one namespace per page, and report which fail. Not part of
`mkdocs build` (it compiles dozens of programs: minutes on a CPU).

    python scripts/check_docs_examples.py [docs/PAGE.md ...]
"""

from __future__ import annotations

import re
import sys
import time
import traceback
from pathlib import Path

BLOCK = re.compile(r"^```python\n(.*?)^```", re.M | re.S)


def run_page(path: Path) -> int:
    namespace: dict = {"__name__": "__docs__"}
    failures = 0
    for k, code in enumerate(BLOCK.findall(path.read_text(encoding="utf-8"))):
        start = time.perf_counter()
        try:
            exec(compile(code, f"{path}:block{k}", "exec"), namespace)
            status = "ok"
        except Exception:
            failures += 1
            status = "FAILED\n" + traceback.format_exc()
        print(f"{path} block {k}: {status} ({time.perf_counter() - start:.1f} s)", flush=True)
    return failures


def main(argv):
    root = Path(__file__).resolve().parent.parent
    pages = [Path(a) for a in argv] or sorted((root / "docs").glob("*.md"))
    failures = sum(run_page(p) for p in pages)
    print(f"{failures} failing block(s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
