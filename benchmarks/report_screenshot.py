"""Screenshot a report in headless Chromium (for docs/report.png) and say whether every picture loaded.

    python -m benchmarks.report_screenshot [--report .sweet/reports/latest/report.html] [--out docs/report.png]
"""

import argparse
import sys

from sweet_pipeline.evaluation.browser import inspect_page


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", default=".sweet/reports/latest/report.html", help="report.html to open")
    p.add_argument("--out", default="docs/report.png", help="where to write the full-page screenshot")
    p.add_argument("--width", type=int, default=1280, help="viewport width in pixels (default 1280)")
    args = p.parse_args()
    info = inspect_page(args.report, args.out, args.width)
    broken = [i["alt"] for i in info["images"] if not i["ok"]]
    print(f"{len(info['images'])} pictures, {len(broken)} broken; tables: {info['tables']}; screenshot {args.out}")
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
