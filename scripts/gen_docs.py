#!/usr/bin/env python
"""Write the generated parts of the documentation from the code: the table of detect()'s
defaults in docs/USER_GUIDE.md (between the ``defaults-table`` markers), made from detect()'s
signature by :func:`fruitcluster.cli._common.defaults_markdown`.

    python scripts/gen_docs.py          # rewrite the table
    python scripts/gen_docs.py --check  # exit 1 if it is out of date (tests/test_docs.py checks too)
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from fruitcluster.cli._common import defaults_markdown

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "USER_GUIDE.md"
BLOCK = re.compile(r"(<!-- defaults-table:begin -->\n).*?(<!-- defaults-table:end -->)", re.S)


def render(text: str) -> str:
    """``text`` with the defaults table replaced by the generated one."""
    if not BLOCK.search(text):
        raise SystemExit(f"{GUIDE}: no defaults-table markers")
    return BLOCK.sub(lambda m: m.group(1) + defaults_markdown() + "\n" + m.group(2), text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check, do not write")
    args = ap.parse_args(argv)
    old = GUIDE.read_text(encoding="utf-8")
    new = render(old)
    if args.check:
        if new != old:
            print(f"{GUIDE} is out of date: run python scripts/gen_docs.py", file=sys.stderr)
            return 1
        return 0
    if new != old:
        GUIDE.write_text(new, encoding="utf-8")
        print(f"wrote {GUIDE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
