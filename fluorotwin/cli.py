"""The `fluorotwin` command line: ``demo | bench | eval | command``.

Every sub-command takes ``--device cpu|cuda``, ``--seed`` and ``--output DIR``; ``fluorotwin --debug ...``
shows the full traceback of an error, which is otherwise printed as one line with the fix. Progress bars
(tqdm, the `progress` extra) appear on anything longer than a few seconds when tqdm is installed and
stderr is a terminal; ``--quiet`` turns them off.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from .demo import DEFAULT_PROMPTS, format_table, progress


class CliError(Exception):
    """An error whose message already says what to do; printed as one line."""


# ---------------------------------------------------------------------------------------------- helpers
def _device(name: str) -> str:
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise CliError("--device cuda: no CUDA device is available to torch here; use --device cpu")
    return name


def _output(path: str) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise CliError(f"--output {path}: cannot create the folder ({error.strerror}); choose a writable "
                       "path") from error
    return out


def _common(parser: argparse.ArgumentParser, output: str) -> None:
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                        help="where tensors and kernels run (default: cpu)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw (default: 0)")
    parser.add_argument("--output", default=output, metavar="DIR",
                        help=f"folder for tables, JSON and figures (default: {output})")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    # SUPPRESS keeps `fluorotwin --debug demo` working: the sub-command would otherwise reset it to False.
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the full traceback of an error")


# ---------------------------------------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    result = run_demo(_output(args.output), prompts=args.prompts, seed=args.seed, device=_device(args.device),
                      severity=args.severity, image_size=args.image_size, spacing_mm=args.spacing_mm,
                      grid_mm=args.grid_mm,
                      figure=not args.no_figure, show_progress=not args.quiet)
    print(format_table(result.rows))
    print(f"{len(result.rows)} prompts localized in {result.seconds:.1f} s (one fused pass, {args.device})")
    for path in result.files:
        print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------------------------- bench
def _benchmarks_dir(path: str | None) -> Path:
    checkout = Path(__file__).resolve().parents[1] / "benchmarks"
    candidates = [Path(path)] if path else [Path.cwd() / "benchmarks", checkout]
    for candidate in candidates:
        if candidate.is_dir() and any(candidate.glob("bench_*.py")):
            return candidate
    where = ", ".join(str(c) for c in candidates)
    raise CliError(f"--benchmarks: no bench_*.py scripts found in {where}; run from a fluorotwin checkout "
                   "or pass --benchmarks DIR")


def _cmd_bench(args: argparse.Namespace) -> int:
    folder = _benchmarks_dir(args.benchmarks)
    scripts = sorted(folder.glob("bench_*.py"))
    if args.only:
        scripts = [s for s in scripts if any(name in s.stem for name in args.only)]
        if not scripts:
            raise CliError(f"--only {' '.join(args.only)}: matches none of the benchmarks in {folder}")
    out = _output(args.output)
    _device(args.device)
    summary = []
    for script in scripts:
        json_path = out / f"{script.stem}.json"
        # The benchmark scripts' shared interface: --smoke (CI size) and --json PATH; --device goes to
        # the scripts that declare it (a kernel benchmark may time every device it finds).
        command = [sys.executable, str(script), "--json", str(json_path)]
        if '"--device"' in script.read_text():
            command += ["--device", args.device]
        if args.size == "smoke":
            command.append("--smoke")
        start = time.perf_counter()
        print(f"## {script.stem}", flush=True)
        # Stream the benchmark's table as it is printed (a full run takes minutes); keep the tail for errors.
        tail: collections.deque[str] = collections.deque(maxlen=20)
        with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) as process:
            for line in process.stdout:
                print(line.rstrip(), flush=True)
                if line.strip():
                    tail.append(line.strip())
        seconds = time.perf_counter() - start
        if process.returncode != 0:
            last = tail[-1] if tail else "(no message)"
            raise CliError(f"{script.name} failed (exit {process.returncode}): {last}; rerun it alone with "
                           f"`{' '.join(command)}` to see the full output")
        print(f"({script.stem}: {seconds:.1f} s)")
        summary.append({"benchmark": script.stem, "seconds": seconds, "json": str(json_path)})
    (out / "bench_summary.json").write_text(json.dumps({"size": args.size, "runs": summary}, indent=2))
    print(f"wrote {out / 'bench_summary.json'}")
    return 0


# ---------------------------------------------------------------------------------------------- eval
#: `fluorotwin.evaluate` metric names -> the paper table's column stems (`fluorotwin.viz.paper_table`).
EVAL_METRICS = {"centroid_error": "centroid_error_mm", "precision_box": "bbox_precision",
                "recall_box": "bbox_recall"}


def _executor(args: argparse.Namespace) -> object | None:
    if not args.scheduler:
        return None
    try:
        from dask.distributed import Client
    except ImportError as error:
        raise CliError("--scheduler needs dask.distributed: pip install fluorotwin[dask]") from error
    return Client(args.scheduler).get_executor()


def _cmd_eval(args: argparse.Namespace) -> int:
    from .evaluate import paper_protocol
    from .phantom import torso
    from .twin import config_from

    configs = [config_from(rule) for rule in args.rules]
    out = _output(args.output)
    _device(args.device)
    phantoms = [torso(seed=args.seed + i, spacing_mm=args.spacing_mm)
                for i in progress(range(args.phantoms), desc="phantoms", enabled=not args.quiet)]
    severity: str | float = "paper" if args.severity is None else args.severity
    result = paper_protocol(phantoms, args.prompts, n_views=args.views, total_subsets=args.subsets,
                            configs=configs, severity=severity, seed=args.seed, executor=_executor(args),
                            max_workers=args.workers, progress=not args.quiet)
    result.save_json(str(out / "evaluation.json"))
    files = [out / "evaluation.json"]
    for config in configs:
        table = result.table(config)
        rows = [{"prompt": prompt, "n": row["n"], "empty": row["empty"],
                 **{f"{EVAL_METRICS.get(m, m)}_{stat}": row[m][k] for m in EVAL_METRICS
                    for k, stat in enumerate(("mean", "std"))}} for prompt, row in table.items()]
        slug = "".join(ch if ch.isalnum() else "_" for ch in config.name)
        csv_path = out / f"evaluation_{slug}.csv"
        _write_csv(csv_path, rows)
        files.append(csv_path)
        print(f"## {config.name}: {result.n_subsets} view subsets, {len(phantoms)} phantom(s)")
        print(format_table(rows, [("prompt", "prompt", "{}"), ("n", "n", "{}"),
                                  ("centroid_error_mm_mean", "centroid error (mm)", "{:.1f}"),
                                  ("centroid_error_mm_std", "± std", "{:.1f}"),
                                  ("bbox_precision_mean", "bbox precision", "{:.2f}"),
                                  ("bbox_recall_mean", "bbox recall", "{:.2f}")]))
        if not args.no_figure and rows:
            from . import viz

            for metric, column in EVAL_METRICS.items():
                means = {prompt: row[metric] for prompt, row in table.items()}
                fig = viz.plot_per_prompt(means, metric=column, paper="3d",
                                          label=f"fluorotwin ({config.name})")
                path = out / f"per_prompt_{column}_{slug}.png"
                fig.savefig(path, dpi=110)
                files.append(path)
    for path in files:
        print(f"wrote {path}")
    return 0


def _write_csv(path: Path, rows: list[dict]) -> None:
    import csv

    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["prompt"])
        writer.writeheader()
        writer.writerows(rows)


# ---------------------------------------------------------------------------------------------- command
def _cmd_command(args: argparse.Namespace) -> int:
    from .command import OpenAIInterpreter, run_session, simulated_assistant

    if args.model and not args.llm_url:
        raise CliError("--model needs --llm-url (the OpenAI-compatible endpoint, e.g. http://localhost:8000/v1)")
    _device(args.device)
    out = _output(args.output)
    lines: list[str] | None = None
    if args.script:
        script = Path(args.script)
        if not script.is_file():
            raise CliError(f"--script {args.script}: no such file")
        lines = script.read_text().splitlines()
    interpreter = None
    if args.llm_url:
        api_key = os.environ.get(args.api_key_env) if args.api_key_env else None
        interpreter = OpenAIInterpreter(args.llm_url, args.model or "gpt-4o", api_key=api_key)
    assistant = simulated_assistant(interpreter, seed=args.seed, severity=args.severity,
                                    image_size=(args.image_size, args.image_size))
    if lines is None:
        print(f"fluorotwin command ({assistant.interpreter!r}, simulated Loop-X over the torso phantom): one "
              f"command a line, e.g. 'acquire', 'rotate 30 degrees LAO', 'collimate on the liver'; 'quit' "
              f"ends. Images go to {out}/", file=sys.stderr)
    results = run_session(assistant, lines if lines is not None else sys.stdin, out)
    failed = sum(not r.ok for r in results)
    print(f"{len(results)} commands, {failed} not done; images in {out}/")
    return 0


# ---------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the `fluorotwin` command (exposed for documentation and tests)."""
    parser = argparse.ArgumentParser(
        prog="fluorotwin",
        description="3D localization of named anatomy from a few C-arm X-ray images: demo, benchmarks, "
                    "evaluation and the command layer.",
        epilog="Run `fluorotwin <command> --help` for each command's options.")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="{demo,bench,eval,command}", required=True)

    demo = sub.add_parser("demo", help="localize anatomy in 3D on the embedded phantom (< 1 minute)",
                          description="Acquire a short simulated sequence (AP, lateral, oblique) of the "
                                      "embedded torso phantom, localize prompts in 3D with the digital twin, "
                                      "print the errors and write a figure.")
    _common(demo, "demo_output")
    demo.add_argument("--prompts", nargs="+", default=list(DEFAULT_PROMPTS), metavar="PROMPT",
                      help=f"anatomy to localize (default: {', '.join(DEFAULT_PROMPTS)})")
    demo.add_argument("--severity", type=float, default=0.0,
                      help="segmentation error strength of the oracle (0 = exact masks; default: 0)")
    demo.add_argument("--image-size", type=int, default=256, help="image side in pixels (default: 256)")
    demo.add_argument("--spacing-mm", type=float, default=3.0, help="phantom voxel size in mm (default: 3)")
    demo.add_argument("--grid-mm", type=float, default=3.0,
                      help="voxel size of the twin's fusion grid in mm (default: 3, the paper's)")
    demo.add_argument("--no-figure", action="store_true", help="skip the figure (no matplotlib needed)")
    demo.set_defaults(func=_cmd_demo)

    bench = sub.add_parser("bench", help="run the benchmark suite and write JSON",
                           description="Run benchmarks/bench_*.py at a size, print their tables and write "
                                       "one JSON per benchmark plus bench_summary.json.")
    _common(bench, "bench_output")
    bench.add_argument("--size", choices=("smoke", "full"), default="full",
                       help="problem size: smoke takes seconds, for CI, with no speed claim; full is the "
                            "benchmarks' own sizes (default: full)")
    bench.add_argument("--only", nargs="+", metavar="NAME",
                       help="run only benchmarks whose name contains NAME")
    bench.add_argument("--benchmarks", metavar="DIR", help="folder of bench_*.py (default: ./benchmarks)")
    bench.set_defaults(func=_cmd_bench)

    evaluate = sub.add_parser("eval", help="the paper's evaluation protocol on phantoms",
                              description="Post-hoc evaluation over view subsets (the paper's protocol): "
                                          "per-prompt centroid error and bbox precision/recall, as CSV, "
                                          "JSON and a plot per metric beside the paper's values.")
    _common(evaluate, "eval_output")
    evaluate.add_argument("--phantoms", type=int, default=1, help="number of phantoms, seeds seed, seed+1, "
                                                                  "... (default: 1)")
    evaluate.add_argument("--spacing-mm", type=float, default=3.0, help="phantom voxel size (default: 3)")
    evaluate.add_argument("--prompts", nargs="+", metavar="PROMPT",
                          help="prompts (default: those of the paper's tables the phantom has)")
    evaluate.add_argument("--rules", nargs="+", default=["paper"], metavar="RULE",
                          help="fusion configurations to compare on the same subsets: paper, "
                               "consensus+trim (the twin's default), mean, vote (default: paper)")
    evaluate.add_argument("--views", type=int, default=46, help="views per phantom (the paper's 46)")
    evaluate.add_argument("--subsets", type=int, default=2000,
                          help="view subsets per phantom (about the paper's 1990; default: 2000)")
    evaluate.add_argument("--severity", type=float, default=None,
                          help="oracle error strength (default: calibrated to the paper's per-prompt DICE)")
    evaluate.add_argument("--workers", type=int, default=None,
                          help="local worker processes (default: one per CPU core)")
    evaluate.add_argument("--scheduler", metavar="ADDRESS",
                          help="Dask scheduler address (tcp://host:8786) to run on; needs fluorotwin[dask]")
    evaluate.add_argument("--no-figure", action="store_true", help="skip the per-prompt plots")
    evaluate.set_defaults(func=_cmd_eval)

    command = sub.add_parser("command", help="interactive session: text commands drive a simulated C-arm",
                             description="Type commands (\"show me the lateral view of the sacrum\", "
                                         "\"collimate on the liver\"); each reply and the images it "
                                         "produces are written to --output. Ctrl-D or 'quit' ends it.")
    _common(command, "command_output")
    command.add_argument("--llm-url", metavar="URL", help="OpenAI-compatible endpoint (default: the embedded "
                                                           "rule-based interpreter)")
    command.add_argument("--model", help="model name at --llm-url (default: gpt-4o)")
    command.add_argument("--api-key-env", metavar="VAR", default="OPENAI_API_KEY",
                         help="environment variable holding the API key (default: OPENAI_API_KEY)")
    command.add_argument("--script", metavar="FILE", help="read commands from FILE instead of the terminal")
    command.add_argument("--severity", type=float, default=0.0, help="oracle segmentation error (default: 0)")
    command.add_argument("--image-size", type=int, default=128,
                         help="acquired image side, pixels (default: 128)")
    command.set_defaults(func=_cmd_command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `fluorotwin` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("fluorotwin: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # one readable line instead of a traceback, unless --debug
        if args.debug:
            raise
        message = " ".join((str(error) or type(error).__name__).split())
        kind = "" if isinstance(error, CliError) else f"{type(error).__name__}: "
        print(f"fluorotwin {args.command}: error: {kind}{message} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


__all__ = ["EVAL_METRICS", "CliError", "build_parser", "main"]


if __name__ == "__main__":
    sys.exit(main())
