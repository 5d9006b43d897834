"""Language: instruction text -> instruction embedding for the policy (lifecycle node ``language``).

Input ``/t3dp/instruction`` (std_msgs/String) from any reliable publisher, latched (transient local: a late
language node still gets the last instruction) or not (``ros2 topic pub`` defaults):
:data:`t3dp_nodes.qos.INSTRUCTION_SUBSCRIPTIONS`. The same text again within :data:`DUPLICATE_WINDOW_S` is taken for
the same sample delivered through the second subscription and ignored. Each instruction is checked with the task's ``parse_instruction`` (param ``task``, one of
:data:`t3dp_core.tasks.TASKS`): it must follow the task's template and ask for a feasible specification. A text
side that reads the numbers in any wording that names them (a ``slots`` bundle) checks instead
(:meth:`t3dp_core.models.condition.TextConditioner.check_instruction`): the instruction must name the task's
subject (``TaskSpec.subject``: "pill bottle", "stapler", "gripper") and no other task's object, its read-out must
know the words naming each number, the numbers must be the task's specification in cm and feasible
(``TaskSpec.check_named_numbers``: the template path's feasibility check), and read a place inside the range its
demonstrations covered.
Accepted instructions are embedded with the text side named by param ``text_encoder``: a policy bundle folder
(its trained text side and fingerprint: what the policy accepts) or an encoder (``"minilm"`` by default: the
projected, LoRA-free c_l of :meth:`TextEncoder.embed`) and published on ``/t3dp/instruction_embedding``
(std_msgs/Float32MultiArray, reliable, transient local, depth 1; encoding in :mod:`t3dp_nodes.codecs`,
with the encoder fingerprint and the instruction in the layout labels). A late subscriber (the policy starting
after the instruction was given) still gets the last embedding.

A rejected instruction produces ``language: warn: instruction rejected: <why>`` on ``/t3dp/status`` and in the
log, and no embedding: a rejection message on the embedding topic (:func:`t3dp_nodes.codecs.rejection_to_msg`)
withdraws the instruction in force, and the policy holds the arm until an accepted one arrives (its
``on_refusal``, ``t3dp_nodes.policy_node``).

Embeddings are cached per instruction text (LRU, ``cache_size``): repeating an instruction re-publishes it
without running the encoder. The encoder is built in ``on_configure`` by :func:`build_embedder` (the one place
a later checkpoint-bundle loader replaces) and freed in ``on_cleanup``.

From configure to cleanup the node offers its liveliness on ``/t3dp/alive/language`` (DDS liveliness, 0.5 s
lease; :class:`t3dp_nodes.status.AliveBeacon`), which the policy may watch (its ``watch_nodes``).

Run: ``python -m t3dp_nodes.language_node --ros-args -p task:=move_pill_bottle``.
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float32MultiArray, String

from t3dp_core import graph
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.tasks import TASKS, InstructionError, TaskSpec, get_task
from t3dp_nodes import qos
from t3dp_nodes.runner import ReleasingNode, run_node
from t3dp_nodes.codecs import embedding_to_msg, rejection_to_msg
from t3dp_nodes.params import (
    ParameterValidationError,
    ParamSpec,
    as_bool,
    as_float,
    as_int,
    declare_parameters,
    non_empty_string,
    one_of,
    read_parameters,
)
from t3dp_nodes.status import StatusReporter, ros_reporter

NODE_NAME = "language"
INSTRUCTION_TOPIC = graph.INSTRUCTION
EMBEDDING_TOPIC = graph.EMBEDDING
STATUS_TOPIC = graph.STATUS

Embed = Callable[[str], np.ndarray]


class EmbedderError(RuntimeError):
    """The text encoder cannot be built or returned an unusable embedding."""


@dataclass(frozen=True)
class Embedder:
    """An embedding function (one instruction -> (D,) float32) and the fingerprint of what computes it."""

    embed: Embed
    fingerprint: str
    name: str = ""
    #: What the text side read from an instruction, logged when it is accepted (the ``readout`` variant's
    #: predicted outcome); None: nothing readable.
    describe: Callable[[str], str | None] | None = None
    #: The text side's own check of an instruction for a task (raises InstructionError), taken instead of the task's
    #: template (a ``slots`` bundle: :meth:`TextConditioner.check_instruction`); None: the template decides.
    check: Callable[[str, TaskSpec], None] | None = None


#: Embedders a spare built before it was promoted (:func:`standby`), by ``text_encoder`` value.
_PRELOADED: dict[str, Embedder] = {}


def standby(ros_args: list[str]) -> None:
    """A spare language process before its promotion (:mod:`t3dp_nodes.supervisor`, "Standby"): build the
    embedder its params files name (transformers and MiniLM: most of a language node's start-up), so the
    promoted node configures at once. Later ``--params-file`` entries win, as in rclpy."""
    from pathlib import Path

    from t3dp_nodes.graph import file_params

    values: dict = {}
    for flag, arg in zip(ros_args, ros_args[1:]):
        if flag == "--params-file":
            values.update(file_params(Path(arg), NODE_NAME))
    default = next(spec.default for spec in PARAMS if spec.name == "text_encoder")
    name = str(values.get("text_encoder") or default)
    _PRELOADED[name] = _build_embedder(name)


def build_embedder(name: str) -> Embedder:
    """The text side named by param ``text_encoder`` (see :func:`_build_embedder`); one a spare preloaded
    (:func:`standby`) is taken instead, once."""
    preloaded = _PRELOADED.pop(name, None)
    return preloaded if preloaded is not None else _build_embedder(name)


def _build_embedder(name: str) -> Embedder:
    """The text side named by param ``text_encoder``, loaded offline.

    * A bundle (or text checkpoint) folder - one holding ``text.json`` - gives its trained text side
      (:class:`t3dp_core.models.condition.TextConditioner`: LoRA merged, projection per variant) and its
      fingerprint, the one the policy bundle checks. A ``none``-variant bundle has no text side:
      :class:`EmbedderError`.
    * Otherwise an alias, HF cache id or encoder directory: the projected, LoRA-free embedding of
      :meth:`TextEncoder.embed` with the encoder's fingerprint (a bundle refuses it).
    """
    from pathlib import Path

    from t3dp_core.models.condition import TEXT_META, ConditionError, TextConditioner
    from t3dp_core.models.text_encoder import TextEncoder, TextEncoderConfig, TextEncoderNotFoundError

    if (Path(name).expanduser() / TEXT_META).is_file():
        try:
            conditioner = TextConditioner.load(Path(name).expanduser())
        except (ConditionError, TextEncoderNotFoundError, OSError, ValueError, KeyError) as exc:
            raise EmbedderError(f"cannot load the text side of {name!r}: {exc}") from exc
        if conditioner.cond_dim == 0:
            raise EmbedderError(f"{name!r} is a variant {conditioner.variant.name!r} bundle: it takes no instruction")
        if conditioner.encoder is not None and not conditioner.reads_wording:  # slots runs no transformer
            conditioner.encoder.warm_up()  # the trace of a new instruction's encoding, made at start-up
        return Embedder(embed=conditioner.embed, fingerprint=conditioner.fingerprint, name=name, describe=conditioner.describe,
                        check=conditioner.check_instruction if conditioner.reads_wording else None)

    try:
        encoder = TextEncoder.from_config(TextEncoderConfig(model=name))
    except (TextEncoderNotFoundError, OSError, ValueError) as exc:
        raise EmbedderError(f"cannot load text encoder {name!r}: {exc}") from exc
    encoder.warm_up()

    def embed(text: str) -> np.ndarray:
        return encoder.embed([text], projected=True)[0].detach().cpu().numpy().astype(np.float32)

    return Embedder(embed=embed, fingerprint=encoder.fingerprint(), name=name)


@dataclass(frozen=True)
class LanguageResult:
    """Outcome of one instruction: ``embedding`` when accepted, else ``error`` (why it was rejected)."""

    instruction: str
    embedding: InstructionEmbedding | None
    error: str | None = None
    cached: bool = False


class LanguageLogic:
    """Check + embed + cache; ROS-free. ``embed`` maps one instruction to a (D,) vector; ``check`` (raises
    InstructionError) replaces the task's template check (:attr:`Embedder.check`), with the task's subject still
    required (:meth:`TaskSpec.check_subject`)."""

    def __init__(self, task: TaskSpec, *, embed: Embed, fingerprint: str, cache_size: int = 64,
                 check: Callable[[str, TaskSpec], None] | None = None) -> None:
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self.task = task
        self._text_check = check
        self._embed = embed
        self.fingerprint = fingerprint
        self.cache_size = cache_size
        self._cache: OrderedDict[str, InstructionEmbedding] = OrderedDict()
        self.calls = 0  # encoder invocations (for tests and diagnostics)

    @staticmethod
    def normalise(text: str) -> str:
        """Whitespace runs (newlines included) collapsed to one space, ends stripped."""
        return " ".join(str(text).split())

    def on_instruction(self, text: str) -> LanguageResult:
        """Check ``text`` against the task and embed it (or return the cached embedding)."""
        instruction = self.normalise(text)
        try:
            if self._text_check is None:
                self.task.parse_instruction(instruction)
            else:  # the text side reads the wording; the instruction must still be about this task's object
                self.task.check_subject(instruction)
                self._text_check(instruction, self.task)
        except InstructionError as exc:
            return LanguageResult(instruction, None, str(exc))
        hit = self._cache.get(instruction)
        if hit is not None:
            self._cache.move_to_end(instruction)
            return LanguageResult(instruction, hit, None, cached=True)
        self.calls += 1
        vector = np.asarray(self._embed(instruction), dtype=np.float32).reshape(-1)
        if vector.size == 0 or not np.all(np.isfinite(vector)):
            return LanguageResult(instruction, None, "the text encoder returned an empty or non-finite embedding")
        emb = InstructionEmbedding(vector=vector, fingerprint=self.fingerprint, instruction=instruction)
        self._cache[instruction] = emb
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return LanguageResult(instruction, emb, None)


#: The same instruction text arriving again within this time [s] is a duplicate delivery, not a new instruction.
DUPLICATE_WINDOW_S = 0.5

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("task", "move_pill_bottle", "task family whose template and feasible region instructions must follow",
              check=one_of(TASKS)),
    ParamSpec("text_encoder", "minilm", "text side: a policy bundle folder (its trained text side and fingerprint), "
              "or an encoder alias (minilm, clip), HF cache id or local directory",
              check=non_empty_string()),
    ParamSpec("cache_size", 64, "instructions whose embeddings are kept", check=as_int(lo=1, hi=100_000)),
    ParamSpec("status_period_s", 2.0, "the same problem is reported at most once per this period [s]",
              check=as_float(lo=0.0, hi=3600.0)),
    ParamSpec("autostart", True, "main(): configure and activate on start", check=as_bool()),
)


class LanguageNode(ReleasingNode):
    """Lifecycle node; the encoder and publishers are made in on_configure, the subscription in on_activate.

    ``embedder_factory`` (default :func:`build_embedder`) maps the ``text_encoder`` parameter to an
    :class:`Embedder`; tests inject a cheap one.
    """

    def __init__(
        self,
        *,
        node_name: str = NODE_NAME,
        embedder_factory: Callable[[str], Embedder] = build_embedder,
        **kwargs: Any,
    ) -> None:
        super().__init__(node_name, **kwargs)
        declare_parameters(self, PARAMS)
        self._factory = embedder_factory
        self.logic: LanguageLogic | None = None
        self._describe: Callable[[str], str | None] | None = None
        self.status: StatusReporter | None = None
        self._status_pub = None
        self._emb_pub = None
        self._subs: list = []
        self._last_rx: tuple[str, float] | None = None

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            values = read_parameters(self, PARAMS)
            embedder = self._factory(values["text_encoder"])
            self._describe = embedder.describe
            self.logic = LanguageLogic(
                get_task(values["task"]),
                embed=embedder.embed,
                fingerprint=embedder.fingerprint,
                cache_size=values["cache_size"],
                check=embedder.check,
            )
        except (ParameterValidationError, EmbedderError, ValueError, KeyError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._status_pub = self.create_publisher(String, STATUS_TOPIC, qos.STATUS)
        self.status = ros_reporter(self, self._status_pub, period_s=values["status_period_s"], alive=NODE_NAME)
        self._emb_pub = self.create_lifecycle_publisher(Float32MultiArray, EMBEDDING_TOPIC, qos.LATCHED)
        self.get_logger().info(
            f"configured: task {values['task']}, encoder {values['text_encoder']} (fingerprint {embedder.fingerprint})"
        )
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # enable the publisher before a latched instruction arrives
        self._subs = [self.create_subscription(String, INSTRUCTION_TOPIC, self._on_instruction, profile)
                      for profile in qos.INSTRUCTION_SUBSCRIPTIONS]
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._destroy_subscription()
        return super().on_deactivate(state)

    def _destroy_subscription(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []

    def _release(self) -> None:
        self._destroy_subscription()
        if self._emb_pub is not None:
            self.destroy_lifecycle_publisher(self._emb_pub)
        if self._status_pub is not None:
            self.destroy_publisher(self._status_pub)
        self._emb_pub = self._status_pub = None
        self.logic = self._describe = None  # frees the encoder
        if self.status is not None:
            self.status.close()  # its /diagnostics heartbeat and liveliness beacon
        self.status = None

    def _on_instruction(self, msg: String) -> None:
        if self.logic is None or self.status is None:
            return
        now = time.monotonic()
        if self._last_rx is not None and self._last_rx[0] == msg.data and now - self._last_rx[1] < DUPLICATE_WINDOW_S:
            return  # the same sample through the other subscription (a latched publisher matches both)
        self._last_rx = (msg.data, now)
        try:
            result = self.logic.on_instruction(msg.data)
        except Exception as exc:  # noqa: BLE001 - an encoder failure must not kill the node
            self.status.error(f"embedding failed ({type(exc).__name__}): {exc}", key="embed:internal")
            return
        if result.embedding is None:
            self.status.warn(f"instruction rejected: {result.error}", key=f"rejected:{result.instruction}")
            # the instruction in force is withdrawn: the policy holds the arm (its on_refusal) until a valid one
            self._emb_pub.publish(rejection_to_msg(str(result.error), instruction=result.instruction))
            return
        self._emb_pub.publish(
            embedding_to_msg(
                result.embedding.vector,
                fingerprint=result.embedding.fingerprint,
                instruction=result.embedding.instruction,
            )
        )
        read = self._describe(result.instruction) if self._describe is not None else None
        self.status.info(f"instruction accepted: {result.instruction!r}" + (f"; {read}" if read else ""),
                         key=f"accepted:{result.instruction}")


def main(args: list[str] | None = None) -> int:
    """Run the node (configure + activate unless ``autostart`` is false) until Ctrl-C or shutdown."""
    return run_node(LanguageNode, name="language", args=args, threads=1, lifecycle=True)


__all__ = [
    "Embedder",
    "EmbedderError",
    "LanguageLogic",
    "LanguageNode",
    "LanguageResult",
    "build_embedder",
    "main",
]

if __name__ == "__main__":
    sys.exit(main())
