"""Synthesize the spoken-command fixtures with espeak-ng (Debian package `espeak-ng`).

Usage: python tests/data/command_speech/make_wavs.py [OUTPUT_DIR]   (default: this directory)

Each command of `COMMANDS` becomes `<slug>.wav`, 16 kHz mono 16-bit PCM with 0.3 s of silence on
both sides. The voice is espeak-ng's Klatt variant `en-us+klatt` at 160 words/min: its default voice is
transcribed poorly by PocketSphinx (formant-synthesis artefacts), the Klatt one well. (The paper's
"show me the right lung" is heard as "show me the right" by this pair; "left lung" is heard right.)
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from fluorotwin.command.speech import SAMPLE_RATE, read_wav, write_wav

VOICE = ("en-us+klatt", 160)

#: (spoken text, expected wire reply of the interpreter).
COMMANDS = (
    ("take a shot", "action;acquire"),
    ("show me the left lung", "action;highlight;left lung"),
    ("focus in on the lower lumbar vertebrae", "action;collimate;lower lumbar vertebrae"),
    ("give me a lateral view of the sacrum", "action;view;lateral;sacrum"),
    ("tilt ten degrees caudal", "action;move;secondary;-10"),
    ("center on the heart", "action;view;current;heart"),
)


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def synthesize(text: str, path: Path) -> None:
    """Speak `text` into a 16 kHz mono WAV at `path` (espeak-ng writes 22.05 kHz; we resample)."""
    voice, speed = VOICE
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.wav"
        subprocess.run(["espeak-ng", "-v", voice, "-s", str(speed), "-w", str(raw), text], check=True)
        samples = read_wav(raw)
    pad = np.zeros(int(0.3 * SAMPLE_RATE), dtype=np.int16)
    write_wav(path, np.concatenate([pad, samples, pad]))


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for text, _ in COMMANDS:
        synthesize(text, out / f"{slug(text)}.wav")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
