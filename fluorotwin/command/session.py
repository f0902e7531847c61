"""Interactive sessions: a line-oriented loop over an `Assistant`, and a ready simulated setup.

`run_session(assistant, input_stream, output_dir)` reads one command per line, prints each result and
saves every acquired image (and every highlight overlay) as a PNG in `output_dir`; ``quit``/``exit``
or the end of the input ends it. `simulated_assistant(...)` builds the whole simulated stack (torso
phantom, oracle segmenter, digital twin, `SimulatedCArm`) around an interpreter — the embedded rules by
default, an LLM endpoint with ``llm_url``. ``python -m fluorotwin.command [--llm-url URL --model M]``
runs both on the terminal.

PNGs are written with the standard library (zlib), so sessions need no imaging package.
"""

from __future__ import annotations

import os
import struct
import sys
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import TextIO

import torch

from .assistant import Assistant, Result
from .interpreters import Interpreter
from .llm import OpenAIInterpreter

_QUIT = {"quit", "exit", "q"}


def _png(path: Path, pixels: torch.Tensor) -> None:
    """Write (H, W) or (H, W, 3) uint8 pixels as a PNG."""
    array = pixels.contiguous().cpu()
    h, w = array.shape[:2]
    color = 2 if array.ndim == 3 else 0
    rows = array.reshape(h, -1).numpy()
    raw = b"".join(b"\x00" + rows[r].tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
                     + chunk(b"IEND", b""))


def _gray(image: torch.Tensor) -> torch.Tensor:
    """An image windowed to uint8 over its non-blank pixels (0.5 to 99.5 percentiles)."""
    x = image.detach().to(torch.float32).cpu()
    x = x[0] if x.ndim == 3 else x
    values = x[x != 0] if bool((x != 0).any()) else x.flatten()
    lo, hi = torch.quantile(values, 0.005), torch.quantile(values, 0.995)
    scaled = ((x - lo) / (hi - lo).clamp_min(1e-12)).clamp(0, 1)
    return (scaled * 255).round().to(torch.uint8)


def save_images(result: Result, output_dir: str | os.PathLike, stem: str,
                background: torch.Tensor | None = None) -> list[Path]:
    """Save a result's acquired images (`{stem}_image.png`) and overlays (`{stem}_overlay.png`).

    Overlays tint the segmented pixels red on the latest image: one acquired earlier in the same
    result, else `background` ((H, W) image of the current view), else black. Returns the paths written.
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    last_image = None if background is None else _gray(background)
    for i, step in enumerate(result.steps):
        suffix = f"_{i}" if len(result.steps) > 1 else ""
        if step.view is not None and step.view.image is not None:
            last_image = _gray(step.view.image)
            path = out / f"{stem}{suffix}_image.png"
            _png(path, last_image)
            written.append(path)
        if step.overlay is not None:
            base = last_image
            if base is None or base.shape != step.overlay.shape:
                base = torch.zeros(step.overlay.shape, dtype=torch.uint8)
            rgb = base.unsqueeze(-1).repeat(1, 1, 3)
            mask = step.overlay.cpu()
            rgb[mask, 0] = 255
            rgb[mask, 1] = (rgb[mask, 1].float() * 0.5).to(torch.uint8)
            rgb[mask, 2] = (rgb[mask, 2].float() * 0.5).to(torch.uint8)
            path = out / f"{stem}{suffix}_overlay.png"
            _png(path, rgb)
            written.append(path)
    return written


def run_session(assistant: Assistant, input_stream: TextIO | Iterable[str] | None = None,
                output_dir: str | os.PathLike | None = None, *, output: TextIO | None = None,
                prompt: str = "> ") -> list[Result]:
    """Run commands line by line until the input ends or a line says ``quit``/``exit``.

    Parameters
    ----------
    assistant : Assistant
    input_stream : text stream or iterable of str, optional
        One command per line; blank lines are skipped. Default `sys.stdin`.
    output_dir : path, optional
        Where to save images: ``NNN_image.png`` for acquisitions and ``NNN_overlay.png`` for
        highlights, NNN the command's number. None: save nothing.
    output : text stream, optional
        Where results are printed (default `sys.stdout`).
    prompt : str
        Printed before each command when reading an interactive terminal.

    Returns
    -------
    list of Result, one per command.
    """
    lines = sys.stdin if input_stream is None else input_stream
    out = sys.stdout if output is None else output
    interactive = hasattr(lines, "isatty") and lines.isatty()
    results: list[Result] = []
    if interactive:
        out.write(prompt)
        out.flush()
    for line in lines:
        text = line.strip()
        if text.lower() in _QUIT:
            break
        if text:
            result = assistant(text)
            results.append(result)
            status = "ok" if result.ok else "!!"
            out.write(f"[{len(results):03d} {status}] {result.message}\n")
            if output_dir is not None:
                history = getattr(assistant.twin, "history", None)
                before = [v for v in (history or []) if v not in result.views]
                background = before[-1].image if before else None
                for path in save_images(result, output_dir, f"{len(results):03d}", background):
                    out.write(f"      saved {path}\n")
        if interactive:
            out.write(prompt)
        out.flush()
    return results


def simulated_assistant(interpreter: Interpreter | None = None, *, llm_url: str | None = None,
                        model: str = "gpt-4o", seed: int = 0, spacing_mm: float = 4.0,
                        image_size: tuple[int, int] = (128, 128), severity: float = 0.0) -> Assistant:
    """An assistant on a simulated Loop-X (2x binned) over the torso phantom, isocentre at L3/L4.

    Parameters
    ----------
    interpreter : Interpreter, optional
        Default: `OpenAIInterpreter(llm_url, model)` when `llm_url` is given, else `RuleInterpreter()`.
    llm_url, model : str
        OpenAI-compatible endpoint (e.g. ``http://localhost:8000/v1``) and model name; the key comes
        from the environment (`OpenAIInterpreter`).
    seed, spacing_mm : phantom draw and voxel size (`fluorotwin.phantom.torso`); also the twin's grid.
    image_size : (H, W)
        Acquired image size.
    severity : float
        Segmentation error of the oracle segmenter (0 = exact masks).
    """
    from ..geometry.carm import LOOP_X
    from ..phantom import torso
    from ..segment.oracle import OracleSegmenter
    from ..twin import DigitalTwin
    from .device import LOOP_X_LIMITS, SimulatedCArm

    if interpreter is None and llm_url is not None:
        interpreter = OpenAIInterpreter(llm_url, model)
    phantom = torso(seed=seed, spacing_mm=spacing_mm)
    device = SimulatedCArm(phantom, LOOP_X.binned(2), isocenter=(0.0, 0.0, 0.0), image_size=image_size,
                           limits=LOOP_X_LIMITS)
    twin = DigitalTwin(OracleSegmenter(phantom, severity=severity, seed=seed), spacing_mm=spacing_mm)
    return Assistant(interpreter, twin, device)


def main(argv: list[str] | None = None) -> int:
    """``python -m fluorotwin.command``: an interactive simulated session on the terminal."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m fluorotwin.command",
                                     description="Talk to a simulated robotic C-arm (one command per line).")
    parser.add_argument("--llm-url", help="OpenAI-compatible API root, e.g. http://localhost:8000/v1")
    parser.add_argument("--model", default="gpt-4o", help="model name for --llm-url")
    parser.add_argument("--output-dir", default="fluorotwin-session", help="where images are saved")
    parser.add_argument("--seed", type=int, default=0, help="phantom seed")
    args = parser.parse_args(argv)
    assistant = simulated_assistant(llm_url=args.llm_url, model=args.model, seed=args.seed)
    print(f"fluorotwin session ({assistant.interpreter!r}); type 'quit' to end. "
          f"Images go to {args.output_dir}/")
    run_session(assistant, sys.stdin, args.output_dir)
    return 0


__all__ = ["main", "run_session", "save_images", "simulated_assistant"]
