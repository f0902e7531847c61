"""Machine-readable actions for the C-arm assistant: pydantic models and one discriminated union.

Low-level actions drive the device directly (`move`, `acquire`, `stop`, `reset`, `open_collimation`);
high-level actions go through the digital twin (`highlight`, `collimate`, `view`, and `suggest`, which only
advises and never moves the device); `none` is the reply to speech that is not a command. Each model
carries its wire syntax, a description and worked examples as class variables:
`fluorotwin.command.protocol` generates the LLM instruction text from them, so the models are the
single source of truth of the protocol.

Sign convention of `move` (DICOM positioner angles, world = LPS):

* ``primary``: degrees, LAO positive / RAO negative (rotation about the patient's long axis);
* ``secondary``: degrees, cranial positive / caudal negative;
* ``lateral``: mm, toward the patient's left positive (world +x);
* ``longitudinal``: mm, toward the head positive (world +z);
* ``vertical``: mm, up (anterior for a supine patient, world -y) positive.

Translations move the imaging isocentre relative to the patient.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter

from .text import STOP_WORDS, echo

#: Axes measured in degrees; the others are translations in mm.
ANGULAR_AXES = frozenset({"primary", "secondary"})

Axis = Literal["primary", "secondary", "lateral", "longitudinal", "vertical"]
ViewName = Literal["ap", "lateral", "current"]

#: The prompt that means "the anatomy the session is currently about".
CURRENT = "current"


def _check_prompt(value: str) -> str:
    text = " ".join(value.split())
    if not text:
        raise ValueError("prompt: expected a non-empty anatomy description, got an empty string")
    if ";" in text:
        raise ValueError(f"prompt: expected no ';' (the field separator), got {echo(value)}")
    return text


#: An anatomy description: whitespace collapsed, non-empty, no ';'. The field description is the one
#: the LLM instruction text shows for every action with a prompt.
Prompt = Annotated[str, AfterValidator(_check_prompt),
                   Field(description="a concise description of the anatomy, or `current`")]


class _Action(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    #: Wire syntax, with the argument names of the fields.
    syntax: ClassVar[str]
    #: What the action does, for the LLM instruction text.
    description: ClassVar[str]
    #: Worked examples: (user utterance, wire reply).
    examples: ClassVar[tuple[tuple[str, str], ...]] = ()


class Move(_Action):
    """Move one axis of the C-arm by (relative) or to (absolute) a signed amount.

    Parameters
    ----------
    axis : {"primary", "secondary", "lateral", "longitudinal", "vertical"}
        Angles in degrees for primary (LAO+/RAO-) and secondary (cranial+/caudal-); translations of the
        isocentre in mm for lateral (patient's left +), longitudinal (head +) and vertical (up +).
    amount : float
        Degrees or mm, signed as above.
    relative : bool
        True: move by `amount` from the current pose; False: move to `amount`.
    """

    kind: Literal["move"] = "move"
    axis: Axis = Field(description="primary (LAO+/RAO-, degrees) | secondary (cranial+/caudal-, degrees) | "
                       "lateral (patient's left+, mm) | longitudinal (head+, mm) | vertical (up+, mm)")
    amount: float = Field(allow_inf_nan=False,
                          description="signed number, degrees for angles and mm for translations")
    relative: bool = Field(True, description="a plain number moves by the amount; a leading '=' moves to it")

    syntax = "action;move;axis;amount   or   action;move;axis;=amount"
    description = (
        "A `move` action moves one axis of the C-arm. A plain `amount` moves BY that amount from the current "
        "position; `=amount` moves TO that absolute position. Angles are in degrees, translations in mm "
        "(convert cm to mm). Signs: primary LAO positive, RAO negative; secondary cranial positive, caudal "
        "negative; lateral toward the patient's left positive; longitudinal toward the head positive; "
        "vertical up positive. 'Roll over' and 'rotate' mean the primary axis, 'tilt' the secondary axis."
    )
    examples = (
        ("Roll over 30 degrees", "action;move;primary;30"),
        ("Rotate 15 degrees RAO", "action;move;primary;-15"),
        ("Tilt ten degrees caudal", "action;move;secondary;-10"),
        ("Go to 45 LAO", "action;move;primary;=45"),
        ("Move 2 cm toward the feet", "action;move;longitudinal;-20"),
    )

    @property
    def unit(self) -> str:
        """'deg' for angular axes, 'mm' for translations."""
        return "deg" if self.axis in ANGULAR_AXES else "mm"


class Acquire(_Action):
    """Acquire one X-ray image at the current pose (emits radiation)."""

    kind: Literal["acquire"] = "acquire"

    syntax = "action;acquire"
    description = "An `acquire` action takes one X-ray image at the current position."
    examples = (("Take a shot", "action;acquire"),)


class Stop(_Action):
    """Stop all motion and radiation now; the other actions of the same command are dropped."""

    kind: Literal["stop"] = "stop"

    syntax = "action;stop"
    description = ("A `stop` action halts all motion and radiation immediately. Use it whenever the user "
                   "says " + ", ".join(f"'{w}'" for w in STOP_WORDS) + ", even inside a longer sentence.")
    examples = (("Stop!", "action;stop"),)


class Reset(_Action):
    """Return the C-arm to its home pose (AP, home isocentre) and open the collimation."""

    kind: Literal["reset"] = "reset"

    syntax = "action;reset"
    description = "A `reset` action returns the C-arm to its home position."
    examples = (("Go back to the home position", "action;reset"),)


class OpenCollimation(_Action):
    """Open the collimator to the full detector field."""

    kind: Literal["open_collimation"] = "open_collimation"

    syntax = "action;open_collimation"
    description = ("An `open_collimation` action opens the collimator to the full field. "
                   "Closing the collimator onto a structure is the `collimate` action.")
    examples = (
        ("Open the collimator all the way", "action;open_collimation"),
    )


class Highlight(_Action):
    """Show the segmentation of an anatomy on the current image.

    Parameters
    ----------
    prompt : str
        Anatomy description for the segmentation model, or ``"current"`` for the session's anatomy.
    """

    kind: Literal["highlight"] = "highlight"
    prompt: Prompt

    syntax = "action;highlight;prompt"
    description = (
        "A `highlight` action shows the segmentation of an anatomy on the current image, where `prompt` is a "
        "concise description of the desired anatomy or structure, derived from the user input, to be used "
        "as a language prompt for a segmentation model."
    )
    examples = (
        ("Show me the right lung", "action;highlight;right lung"),
    )


class Collimate(_Action):
    """Collimate onto an anatomy localized by the digital twin.

    Parameters
    ----------
    prompt : str
        Anatomy description, or ``"current"`` for the session's anatomy.
    """

    kind: Literal["collimate"] = "collimate"
    prompt: Prompt

    syntax = "action;collimate;prompt"
    description = (
        "A `collimate` action closes the collimator onto an anatomy, where `prompt` is a concise description "
        "of the desired anatomy or structure. If the user refers to the anatomy already being discussed, use "
        "`prompt=current`. 'Focus in on', 'cone down to' and 'collimate to' all mean `collimate`."
    )
    examples = (
        ("Focus in on the lower lumbar vertebrae", "action;collimate;lower lumbar vertebrae"),
        ("Now collimate to it", "action;collimate;current"),
    )


class ViewAction(_Action):
    """Move the C-arm to a view of an anatomy found by the digital twin (patient-specific viewfinding).

    Parameters
    ----------
    view_name : {"ap", "lateral", "current"}
        The orientation: AP, lateral, or the current orientation (re-centred on the anatomy).
    prompt : str
        Anatomy description, or ``"current"`` for the session's anatomy.
    """

    kind: Literal["view"] = "view"
    view_name: ViewName = Field(description="ap | lateral | current")
    prompt: Prompt

    syntax = "action;view;view_name;prompt"
    description = (
        "A `view` action requests a specific view, where `view_name={ap|lateral|current}` and `prompt` is "
        "derived from the user input to be used as a language prompt for a segmentation model. `prompt` "
        "should be a concise description of the desired anatomy or structure. If no anatomy is specified, "
        "use `prompt=current`."
    )
    examples = (
        ("Give me a lateral view of the sacrum", "action;view;lateral;sacrum"),
        ("Centre on the heart", "action;view;current;heart"),
        ("Go to AP", "action;view;ap;current"),
    )


class Suggest(_Action):
    """Advise the next shot of an anatomy (the twin's `suggest_view`), as a message: nothing moves.

    Parameters
    ----------
    prompt : str
        Anatomy description, or ``"current"`` for the session's anatomy.
    """

    kind: Literal["suggest"] = "suggest"
    prompt: Prompt

    syntax = "action;suggest;prompt"
    description = (
        "A `suggest` action asks the digital twin which reachable C-arm view would best pin down an "
        "anatomy's 3D position next, and reports it; it does not move the C-arm (moving there is a later "
        "`move` or `view` command). `prompt` is a concise description of the anatomy, or `current`."
    )
    examples = (
        ("What's the best next shot for the kidneys?", "action;suggest;kidneys"),
        ("Which view next?", "action;suggest;current"),
    )


def _check_question(value: str | None) -> str | None:
    if value is None:
        return None
    text = " ".join(value.split())
    if not text or ";" in text:
        raise ValueError(f"question: expected a non-empty sentence without ';', got {echo(value)}")
    return text


class NoAction(_Action):
    """The reply to speech that is not a command, or to a command too ambiguous to run.

    Parameters
    ----------
    question : str, optional
        What to ask back when a command's sign or axis is ambiguous ("LAO or RAO?"); None for speech
        that is not a command. Either way nothing runs.
    """

    kind: Literal["none"] = "none"
    question: Annotated[str | None, AfterValidator(_check_question)] = Field(
        None, description="optional: a short question back when the command's sign, axis or amount is "
                          "ambiguous (e.g. `LAO or RAO?`); never guess a direction")

    syntax = "action;none   or   action;none;question"
    description = (
        "A `none` action means the speech was not a command for you (conversation, questions to "
        "colleagues), or a command whose direction, axis or amount is ambiguous: then add the question to "
        "ask back. It must be the only action of its reply.")
    examples = (
        ("Can you pass me the drill?", "action;none"),
        ("Rotate thirty degrees LAO, no, RAO", "action;none;LAO or RAO?"),
    )


#: Every action, discriminated on `.kind`.
Action = Annotated[
    Move | Acquire | Stop | Reset | OpenCollimation | Highlight | Collimate | ViewAction | Suggest | NoAction,
    Field(discriminator="kind"),
]

#: The action models in protocol order (the order of the instruction text).
ACTION_MODELS: tuple[type[_Action], ...] = (
    Move, Acquire, Stop, Reset, OpenCollimation, Highlight, Collimate, ViewAction, Suggest, NoAction,
)

#: Validates a dict (e.g. JSON) into the right action model: `ACTION_ADAPTER.validate_python({...})`.
ACTION_ADAPTER: TypeAdapter = TypeAdapter(Action)

#: Actions that move the device or emit radiation, and so pass the assistant's confirmation hook
#: (`suggest` is not one: it only reports a pose).
DEVICE_KINDS = frozenset({"move", "acquire", "reset", "view"})
