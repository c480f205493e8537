"""Put the report of a `jaxdea reproduce` run into the documentation site.

    jaxdea reproduce --quick --seed 0 --out paper-run
    python experiments/docs_reproduce_page.py paper-run [--force]

copies the run's `report.md` and its figures into `docs/reproduce/`, where the site shows
them as "A reproduce run" and the guide pages embed its figures. The report states the
command and the seed that made it; nothing is edited on the way.
"""

import argparse
import shutil
import sys
from pathlib import Path

from jaxdea._reproduce import FIGURES

DOCS = Path(__file__).resolve().parents[1] / "docs" / "reproduce"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="the output folder of a jaxdea reproduce run")
    ap.add_argument("--force", action="store_true", help="replace the report already in docs/reproduce/")
    args = ap.parse_args(argv)
    files = ["report.md", *FIGURES.values()]
    missing = [f for f in files if not (args.run / f).is_file()]
    if missing:
        print(f"error: {args.run} is not a complete reproduce run: missing {', '.join(missing)}", file=sys.stderr)
        return 2
    if not args.force and (DOCS / "report.md").exists():
        print(f"error: refusing to overwrite {DOCS}/report.md (pass --force)", file=sys.stderr)
        return 2
    DOCS.mkdir(parents=True, exist_ok=True)
    for f in files:
        shutil.copyfile(args.run / f, DOCS / f)
    print(f"copied {len(files)} files from {args.run} to {DOCS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
