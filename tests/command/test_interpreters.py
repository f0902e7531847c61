"""Interpreters: the embedded rules on the corpus, and the OpenAI-compatible client on a local server."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin.command.actions import Acquire, Collimate, Highlight, Move, NoAction, Stop, ViewAction
from fluorotwin.command.interpreters import (
    Context,
    Interpreter,
    InterpreterError,
    OpenAIInterpreter,
    RuleInterpreter,
)
from fluorotwin.command.protocol import format_actions, parse_actions

from .corpus import load_corpus, score

# Measured: 260/260 on the full corpus; 61/62 on its last 62 records when they were still held out
# (written after the rules, scored once before any change). Every phrase must stay right: an ask-back
# rule that catches a legitimate corpus phrase fails here.
CORPUS_THRESHOLD = 1.0


def test_corpus_accuracy():
    records = load_corpus()
    assert len(records) >= 150
    accuracy, failures = score(RuleInterpreter(), records)
    assert accuracy >= CORPUS_THRESHOLD, failures


def test_rule_interpreter_is_an_interpreter():
    assert isinstance(RuleInterpreter(), Interpreter)
    assert isinstance(OpenAIInterpreter("http://127.0.0.1:1/v1", "m"), Interpreter)


@pytest.mark.parametrize(("text", "expected"), [
    ("roll over thirty degrees and take a shot", [Move(axis="primary", amount=30), Acquire()]),
    ("tilt twenty five degrees caudal", [Move(axis="secondary", amount=-25)]),
    ("rotate to 45 LAO", [Move(axis="primary", amount=45, relative=False)]),
    ("move 2 cm toward the feet", [Move(axis="longitudinal", amount=-20)]),
    ("column 8 to the lumber spine", [Collimate(prompt="lumbar vertebrae")]),
    ("take a shot, no wait, stop", [Stop()]),
    ("what a day", [NoAction()]),
])
def test_hand_checked_phrasings(text, expected):
    assert RuleInterpreter()(text) == expected


def test_references_resolve_from_context_and_without_it_become_current():
    rules = RuleInterpreter()
    context = Context([Highlight(prompt="right kidney")])
    assert rules("now collimate to it", context) == [Collimate(prompt="right kidney")]
    assert rules("now collimate to it") == [Collimate(prompt="current")]
    context.record([ViewAction(view_name="lateral", prompt="right kidney")])
    same = rules("same view of the left one", context)
    assert same == [ViewAction(view_name="lateral", prompt="left kidney")]
    # Within one utterance, "it" is the anatomy named earlier in the utterance.
    assert rules("highlight the spleen and collimate to it", context)[1] == Collimate(prompt="spleen")


def test_context_properties():
    context = Context()
    assert context.current_prompt is None and context.last_view_name is None and context.last_move is None
    context.record([Move(axis="primary", amount=10), Highlight(prompt="liver"), Collimate(prompt="current"),
                    ViewAction(view_name="ap", prompt="current"),
                    Move(axis="primary", amount=5, relative=False)])
    assert context.current_prompt == "liver"
    assert context.last_view_name == "ap"
    assert context.last_move == Move(axis="primary", amount=10)


def test_bad_arguments():
    with pytest.raises(TypeError, match="text: expected a str"):
        RuleInterpreter()(None)
    with pytest.raises(TypeError, match="context: expected a Context"):
        RuleInterpreter()("take a shot", context=[])
    with pytest.raises(ValueError, match="default_angle: expected a positive"):
        RuleInterpreter(default_angle=0)
    with pytest.raises(ValueError, match="base_url: expected an http"):
        OpenAIInterpreter("localhost:8000", "m")
    with pytest.raises(ValueError, match="timeout: expected a positive"):
        OpenAIInterpreter("http://x/v1", "m", timeout=0)


# ------------------------------------------------------------------------------ local OpenAI server
class _Server:
    """A chat-completions server on 127.0.0.1 whose behaviour is chosen by the request's model name."""

    def __init__(self) -> None:
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            timeout = 5.0  # a stuck connection ends by itself: the server never outlives its test by much

            def log_message(self, *args):  # keep test output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), **body})
                model = body["model"]
                attempt = sum(1 for r in server.requests if r["model"] == model)
                if model == "error500":
                    self._send(500, b'{"error": "boom"}')
                    return
                if model == "echo-auth":  # a server whose error page echoes the request's credentials
                    echoed = {"error": f"bad key {self.headers.get('Authorization')}"}
                    self._send(500, json.dumps(echoed).encode())
                    return
                if model == "slow":
                    time.sleep(1.0)
                reply = {
                    "canned": "Sure.\naction;move;primary;30\naction;acquire",
                    "fix-once": "I think you mean rotate" if attempt == 1 else "action;move;primary;=-15",
                    "malformed": "action;move;primary;lots",
                    "slow": "action;acquire",
                    "stop-and-garbage": "action;stop\naction;move;primary;lots",
                    "none": "action;none",
                    "leak": f"action;move;primary;{SECRET}",
                }[model]
                payload = {"choices": [{"message": {"role": "assistant", "content": reply}}]}
                self._send(200, json.dumps(payload).encode())

            def _send(self, status, data):
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (the timeout test): nobody is left to answer

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    with _Server() as s:
        yield s


SECRET = "sk-test-SECRET-123"


def test_canned_reply_is_parsed_and_key_sent_as_bearer(server):
    llm = OpenAIInterpreter(server.url, "canned", api_key=SECRET)
    assert llm("roll over 30 and shoot") == [Move(axis="primary", amount=30), Acquire()]
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["auth"] == f"Bearer {SECRET}"
    system, user = request["messages"]
    assert system["role"] == "system" and "action;view;view_name;prompt" in system["content"]
    assert user == {"role": "user", "content": "roll over 30 and shoot"}
    assert SECRET not in repr(llm)


def test_key_from_environment(server, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.setenv("FLUOROTWIN_LLM_API_KEY", SECRET)
    OpenAIInterpreter(server.url, "canned")("take a shot")
    assert server.requests[-1]["auth"] == f"Bearer {SECRET}"
    monkeypatch.delenv("FLUOROTWIN_LLM_API_KEY")
    OpenAIInterpreter(server.url, "canned")("take a shot")
    assert server.requests[-1]["auth"] is None


def test_context_is_sent(server):
    OpenAIInterpreter(server.url, "canned")("collimate to it", Context([Highlight(prompt="liver")]))
    assert "current anatomy is 'liver'" in server.requests[-1]["messages"][1]["content"]


def test_malformed_reply_is_retried_once_with_the_parser_error(server):
    llm = OpenAIInterpreter(server.url, "fix-once")
    assert llm("rotate fifteen RAO, absolute") == [Move(axis="primary", amount=-15, relative=False)]
    _, second = server.requests
    assert len(second["messages"]) == 4
    assert second["messages"][2] == {"role": "assistant", "content": "I think you mean rotate"}
    assert "expected at least one line starting with 'action;'" in second["messages"][3]["content"]


def test_malformed_twice_fails_clearly(server):
    llm = OpenAIInterpreter(server.url, "malformed", api_key=SECRET)
    with pytest.raises(InterpreterError, match=r"malformed twice; no action taken.*amount") as info:
        llm("rotate a lot")
    assert len(server.requests) == 2 and SECRET not in str(info.value)


def test_slow_server_times_out(server):
    llm = OpenAIInterpreter(server.url, "slow", api_key=SECRET, timeout=0.2)
    with pytest.raises(InterpreterError, match=r"timed out after 0\.2 s") as info:
        llm("take a shot")
    assert SECRET not in str(info.value)


def test_server_error_fails_clearly(server):
    llm = OpenAIInterpreter(server.url, "error500", api_key=SECRET)
    with pytest.raises(InterpreterError, match="HTTP 500") as info:
        llm("take a shot")
    assert SECRET not in str(info.value) and len(server.requests) == 1


def test_unreachable_server_fails_clearly():
    with pytest.raises(InterpreterError, match="failed: ConnectError"):
        OpenAIInterpreter("http://127.0.0.1:9/v1", "m", timeout=1)("take a shot")


@pytest.mark.parametrize(("spoken", "value"), [
    ("one hundred and twenty", 120), ("a hundred", 100), ("twenty five", 25), ("ninety nine", 99),
    ("forty", 40), ("zero", 0), ("12", 12), ("7.5", 7.5),
])
def test_number_words(spoken, value):
    assert RuleInterpreter()(f"roll over {spoken} degrees") == [Move(axis="primary", amount=value)]


@given(st.text(max_size=80))
@settings(max_examples=200, deadline=None)
def test_any_text_gives_valid_actions(text):
    actions = RuleInterpreter()(text)
    assert actions and parse_actions(format_actions(actions)) == actions


def test_rules_agree_with_the_llm_instruction_examples():
    from fluorotwin.command.actions import ACTION_MODELS
    from fluorotwin.command.protocol import _SEQUENCE_EXAMPLES

    from .corpus import same_actions

    examples = [e for model in ACTION_MODELS for e in model.examples] + list(_SEQUENCE_EXAMPLES)
    rules = RuleInterpreter()
    wrong = [(u, r) for u, r in examples if not same_actions(rules(u), parse_actions(r))]
    assert not wrong
