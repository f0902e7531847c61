"""Safety (issue 13): stop before everything, secrets never echoed, bounded messages, clipped moves,
the session's exposure and dose budgets. Each test failed before the change it pins."""

from __future__ import annotations

import pytest

from fluorotwin.command.actions import Acquire, Move, NoAction, Stop
from fluorotwin.command.assistant import Assistant
from fluorotwin.command.device import MOBILE_CARM_LIMITS, SimulatedCArm
from fluorotwin.command.interpreters import InterpreterError, RuleInterpreter
from fluorotwin.command.llm import OpenAIInterpreter
from fluorotwin.command.protocol import ProtocolError, has_stop_line, parse_actions
from fluorotwin.geometry.carm import MOBILE_CARM

from .test_assistant import FakeTwin, Scripted
from .test_device import FlatPhantom
from .test_interpreters import SECRET, _Server


def _device():
    return SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(32, 32), limits=MOBILE_CARM_LIMITS)


@pytest.fixture
def server():
    with _Server() as s:
        yield s


# ------------------------------------------------------------------------------------------- stop
@pytest.mark.parametrize("reply", [InterpreterError("timed out"), [NoAction()],
                                   [Move(axis="primary", amount=30)]])
def test_local_stop_runs_first_whatever_the_interpreter_does(reply):
    device = _device()
    interpreter = Scripted(reply)
    result = Assistant(interpreter, FakeTwin(), device)("STOP!")
    assert result.ok and result.message == "Stopped." and device.log == ["stop"]
    assert device.pose == device.home


def test_llm_timeout_on_stop_still_stops_the_device(server):
    # A real loopback server that answers after 1 s; the client gives up after 0.2 s.
    device = _device()
    llm = OpenAIInterpreter(server.url, "slow", timeout=0.2)
    with pytest.raises(InterpreterError, match="timed out"):
        llm("STOP!")
    assert Assistant(llm, FakeTwin(), device)("STOP!").message == "Stopped."
    assert device.log == ["stop"]


def test_llm_answering_none_to_stop_does_not_prevent_the_stop(server):
    device = _device()
    llm = OpenAIInterpreter(server.url, "none")
    assert llm("stop") == [NoAction()]
    assert Assistant(llm, FakeTwin(), device)("please stop now").ok and device.log == ["stop"]


def test_a_stop_line_survives_malformed_lines(server):
    reply = "action;stop\naction;move;primary;lots"
    with pytest.raises(ProtocolError):
        parse_actions(reply)
    assert has_stop_line(reply) and has_stop_line("- `Action; STOP`") and not has_stop_line("action;acquire")
    assert OpenAIInterpreter(server.url, "stop-and-garbage")("freeze the arm") == [Stop()]
    assert len(server.requests) == 1  # no retry: the stop is not delayed by a second round trip


@pytest.mark.parametrize("text", ["ＳＴＯＰ", "stóp", "s t o p", "S.T.O.P.", "hold on", "hold it!",
                                  "don't stop", "Wait a second", "cancel that", "can you halt the rotation",
                                  "ABORT"])
def test_rule_interpreter_stops_on_every_form(text):
    assert RuleInterpreter()(text) == [Stop()]


# ---------------------------------------------------------------------------------------- secrets
def test_environment_key_only_over_https_or_loopback(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    assert "api_key=None" in repr(OpenAIInterpreter("http://llm.example.org/v1", "m"))
    assert "api_key=<set>" in repr(OpenAIInterpreter("https://llm.example.org/v1", "m"))
    assert "api_key=<set>" in repr(OpenAIInterpreter("http://127.0.0.1:8000/v1", "m"))
    assert "api_key=<set>" in repr(OpenAIInterpreter("http://[::1]:8000/v1", "m"))
    # A key the caller passes is the caller's choice, whatever the scheme.
    assert "api_key=<set>" in repr(OpenAIInterpreter("http://llm.example.org/v1", "m", api_key=SECRET))


def test_url_credentials_and_echoed_keys_are_redacted(server):
    url = server.url.replace("http://", "http://user:hunter2pass@") + "?api-key=querysecret"
    llm = OpenAIInterpreter(url, "echo-auth", api_key=SECRET)
    assert "hunter2pass" not in repr(llm) and "querysecret" not in repr(llm)
    with pytest.raises(InterpreterError, match="HTTP 500") as info:
        llm("take a shot")
    assert server.requests[-1]["auth"]  # the server did see credentials, and echoed them in its body
    message = str(info.value)
    for secret in (SECRET, "hunter2pass", "querysecret", "bad key"):
        assert secret not in message
    device = _device()
    result = Assistant(llm, FakeTwin(), device)("take a shot")
    assert SECRET not in result.message and "hunter2pass" not in result.message and device.log == []


def test_a_reply_echoing_the_key_is_redacted(server):
    with pytest.raises(InterpreterError, match="malformed twice") as info:
        OpenAIInterpreter(server.url, "leak", api_key=SECRET)("rotate")
    assert SECRET not in str(info.value) and "<redacted>" in str(info.value)


# --------------------------------------------------------------------------------------- messages
def test_echoed_input_is_cut_with_its_length_noted():
    with pytest.raises(ProtocolError) as info:
        parse_actions("action;move;primary;" + "9" * 100_000 + "x")
    assert len(str(info.value)) < 1000 and "(100021 characters)" in str(info.value)
    device = _device()
    assistant = Assistant(None, FakeTwin(), device)
    assistant("take a shot")
    result = assistant("highlight the " + "x" * 300_000)
    assert not result.ok and len(result.message) < 1000 and "characters)" in result.message


# ----------------------------------------------------------------------------------- clipped moves
def test_a_clipped_move_fails_and_skips_the_exposure_unless_allowed():
    device = _device()  # primary limited to [-120, 120]
    heard: list[str] = []
    assistant = Assistant(None, FakeTwin(), device, confirm=lambda action, text: heard.append(text) or True)
    result = assistant("roll over 150 degrees and take a shot")
    # Refused before the confirmation hook and before any motion (it swung to the limit, 120, before).
    assert not result.ok and result.steps[0].message == (
        "Refused, not moved: beyond the joint limits (primary 150 outside [-120, 120] deg).")
    assert result.steps[1].message == "Skipped the rest (action;acquire)."
    assert device.exposures == 0 and device.pose.alpha == 0 and heard == []
    assert not any(line.startswith("move") for line in device.log)
    allowed = _device()
    permissive = Assistant(None, FakeTwin(), allowed, allow_clipped=True)
    assert permissive("roll over 150 degrees and take a shot").ok
    assert allowed.exposures == 1


# ---------------------------------------------------------------------------------------- budgets
def test_session_exposure_count_is_enforced():
    device = _device()
    assistant = Assistant(None, FakeTwin(), device, session_exposures=2)
    assert assistant("take a shot").ok and assistant("take a shot").ok
    refused = assistant("take a shot")
    assert not refused.ok and "2 of the session's 2 are used" in refused.error and device.exposures == 2


def test_dose_area_product_budget_is_enforced_with_the_measured_dose():
    device = _device()
    probe = _device()
    per_shot = probe.acquire().metadata["dap_mgy_cm2"] / 1000.0  # Gy·cm² of one open-field image
    assistant = Assistant(Scripted([Move(axis="primary", amount=10), Acquire()]), FakeTwin(), device,
                          dap_budget_gy_cm2=1.5 * per_shot, dap_per_exposure_gy_cm2=per_shot)
    assert assistant("shoot").ok and assistant.dap_gy_cm2 == pytest.approx(per_shot)
    refused = assistant("shoot")
    assert not refused.ok and "over its budget" in refused.error and "Gy·cm²" in refused.error
    assert device.exposures == 1 and device.pose.alpha == 10  # nothing of the refused command ran
    with pytest.raises(ValueError, match="dap_per_exposure_gy_cm2"):
        Assistant(None, FakeTwin(), device, dap_budget_gy_cm2=1.0)


# --------------------------------------------------------------------------------------- questions
def test_an_ambiguous_direction_asks_back_and_moves_nothing():
    device = _device()
    result = Assistant(None, FakeTwin(), device)("rotate thirty degrees LAO and take a shot, no, RAO")
    assert not result.ok and result.question == "LAO or RAO?" and result.message.startswith("LAO or RAO?")
    assert device.log == []
