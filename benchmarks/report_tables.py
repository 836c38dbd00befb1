"""Print the report's tables as markdown (for docs/BENCHMARKS.md), from a report.json.

    python -m benchmarks.report_tables [--report .sweet/reports/latest/report.json]
"""

import argparse
import json
from pathlib import Path


def _n(value, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", default=".sweet/reports/latest/report.json", help="report.json to read")
    args = p.parse_args()
    report = json.loads(Path(args.report).read_text())
    print(f"run {report['run_id']}, profile {report['profile']}, {report['created']}\n")
    print("| dataset | method | n | MSE | PSNR | SSIM | LPIPS | task-state px |\n|---|---|---|---|---|---|---|---|")
    for r in report["keyframe_metrics"]:
        print(f"| {r['dataset']} | {r['method']} | {r.get('n')} | {_n(r['mse'])} | {_n(r['psnr'], 2)} | "
              f"{_n(r['ssim'])} | {_n(r.get('lpips'))} | {_n(r.get('task_state_error'), 2)} |")
    print("\n| task | method | seconds per plan | keyframes | frames generated | plans timed |\n"
          "|---|---|---|---|---|---|")
    for r in report["latency"]:
        print(f"| {r['task']} | {r['method']} | {r['seconds_per_plan']:.3f} | {r['keyframes_per_plan']} | "
              f"{r['frames_generated_per_plan']} | {r['plans_timed']} |")
    by_task: dict[str, dict] = {}
    for r in report["latency"]:
        by_task.setdefault(r["task"], {})[r["method"]] = r["seconds_per_plan"]
    for task, m in by_task.items():
        if "wan-tiny" in m and "kontext-tiny" in m:
            print(f"\n{task}: wan-tiny / kontext-tiny seconds per plan = {m['wan-tiny'] / m['kontext-tiny']:.2f}x")
    if report["success_rates"]:
        print("\n| task | variant | target | mode | trials | success % (95% CI) | endpoint MSE cm² |\n"
              "|---|---|---|---|---|---|---|")
        for r in report["success_rates"]:
            mse = "" if r["endpoint_mse"] is None else f"{1e4 * r['endpoint_mse']:.1f}"
            print(f"| {r['task']} | {r['variant']} | {r['target']} | {r['mode']} | {r['trials']} | "
                  f"{100 * r['success_rate']:.1f} ({100 * r['ci_low']:.1f}-{100 * r['ci_high']:.1f}) | {mse} |")


if __name__ == "__main__":
    main()
