"""Speech -> text -> actions on corpus commands synthesized with espeak-ng; prints the success rate.

Usage: python tests/data/command_speech/evaluate.py [N]   (the first N corpus records without context
that contain only words of the recognizer's grammar; default 30). Needs espeak-ng and pocketsphinx.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from make_wavs import slug, synthesize

from fluorotwin.command.interpreters import RuleInterpreter
from fluorotwin.command.protocol import format_actions, parse_actions
from fluorotwin.command.speech import PocketSphinxTranscriber

CORPUS = Path(__file__).parents[1] / "command_corpus.jsonl"


def main(n: int) -> None:
    transcriber, rules = PocketSphinxTranscriber(), RuleInterpreter()
    grammar_words = set(transcriber.grammar.replace("(", " ").replace(")", " ").replace("|", " ").split())
    records = [json.loads(line) for line in CORPUS.read_text().splitlines()]
    chosen = []
    for r in records:
        words = r["text"].lower().replace(",", "").replace("?", "").replace("!", "").split()
        if "context" not in r and set(words) <= grammar_words and r["expected"] != "action;none":
            chosen.append(r)
    chosen = chosen[:n]
    ok, seconds = 0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for r in chosen:
            path = Path(tmp) / f"{slug(r['text'])}.wav"
            synthesize(r["text"], path)
            start = time.perf_counter()
            heard = transcriber.transcribe_file(path)
            seconds += time.perf_counter() - start
            good = rules(heard) == parse_actions(r["expected"])
            ok += good
            print(f"{'ok ' if good else 'BAD'} {r['text']!r} -> heard {heard!r} -> "
                  f"{format_actions(rules(heard))!r}")
    n = len(chosen)
    print(f"{ok}/{n} = {ok / n:.1%} end to end; mean decode {seconds / n:.2f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 30)
