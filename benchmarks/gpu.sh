#!/usr/bin/env bash
# The GPU run of issue 16, in one command on a CUDA machine that already has torch with CUDA:
#   bash benchmarks/gpu.sh [OUT_DIR]
# Installs only the project itself (no dependency changes: --no-deps beside the machine's torch), runs the
# `gpu` tests, the fusion and DRR benchmarks on CUDA, and writes their table, with the card named, into
# docs/benchmarks.md ("GPU run" section) and OUT_DIR (default gpu_output/). Under 8 minutes on an H100.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-gpu_output}"
mkdir -p "$OUT"
python3 -m pip install -q --no-deps -e . 2>/dev/null || export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'gpu.sh: torch sees no CUDA device')"
CARD="$(python3 -c 'import torch; print(torch.cuda.get_device_name())')"
echo "card: $CARD"
timeout 240 python3 -m pytest -q -m gpu -p no:cacheprovider tests 2>&1 | tee "$OUT/gpu_tests.txt" || true
timeout 180 python3 benchmarks/bench_gpu.py --json "$OUT/fusion_cuda.json" | tee "$OUT/fusion_cuda.txt"
timeout 120 python3 benchmarks/bench_drr.py --device cuda --sizes 256 512 --json "$OUT/drr_cuda.json" \
    | tee "$OUT/drr_cuda.txt"
python3 - "$OUT" "$CARD" <<'PY'
import datetime, pathlib, sys
out, card = pathlib.Path(sys.argv[1]), sys.argv[2]
tests = (out / "gpu_tests.txt").read_text().strip().splitlines()[-1:]
body = "\n".join([
    f"## GPU run ({card}, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC)", "",
    "`bash benchmarks/gpu.sh` (targets: fusion >= 2e10 updates/s, 1 mm n = 5 < 20 ms, DRR 512² < 5 ms).", "",
    f"`gpu` tests: {tests[0] if tests else 'no output'}", "", "Fusion (`benchmarks/bench_gpu.py`):", "", "```",
    (out / "fusion_cuda.txt").read_text().rstrip(), "```", "", "DRR (`benchmarks/bench_drr.py --device cuda`):",
    "", "```", (out / "drr_cuda.txt").read_text().rstrip(), "```", ""])
page = pathlib.Path("docs/benchmarks.md")
text = page.read_text()
head = text.split("\n## GPU run (")[0].rstrip("\n")
page.write_text(head + "\n\n" + body)
print(body)
PY
