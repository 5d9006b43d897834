"""The task families: instruction templates, specification vectors, feasible regions and the 20/20 splits.

ROS-free and sim-free so that the language node (which checks instructions), the twin (which builds the
scenes) and the evaluators share one definition.

    >>> task = get_task("move_pill_bottle")
    >>> task.format_instruction((0.31, -0.04))
    'Pick up the pill bottle and place it at x 31 cm, y -4 cm.'
    >>> task.parse_instruction("Pick up the pill bottle and place it at x 31 cm, y -4 cm.")
    array([ 0.31, -0.04])

Location format: integer centimetres, "x 31 cm, y -4 cm" (other formats - metres, millimetres, polar - were
considered; this one reads as the paper's templates do, and every integer is one MiniLM token; it is fixed per
task). Every demonstration's instruction uses the task's ``template`` (phrasing :data:`TRAINED_PHRASING`), and it
is the only one :meth:`TaskSpec.parse_instruction` accepts by default (so the language node, for a bundle that
reads the template only). ``TaskSpec.phrasings`` are other wordings of the same numbers that no demonstration
uses, for measuring what a text side makes of them (``t3dp sim eval --phrasing``, ``t3dp bundle geometry
--phrasing``); ``parse_instruction(..., accept="phrasings")`` (the twin's target) parses them too:

    >>> task.format_instruction((0.31, -0.04), phrasing="swapped")
    'Pick up the pill bottle and place it at y -4 cm, x 31 cm.'

Specifications are in ``base_link`` [m]: the object's final centre on the table (placement tasks) or the tool
point (reach). The feasible region is a box intersected with a maximum radius from the base axis, derived from
the PiPer's straight-down reachability (t3dp_core.kinematics: carry height <= 0.10 m needs r <= 0.36 m).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

NUM_TRAIN = 20
NUM_HELDOUT = 20
NUM_DEV = 10
#: The most training specifications a coverage run takes (:meth:`Task.coverage`): the 20 and 20 more.
MAX_COVERAGE = 40


#: The phrasing of every demonstration's instruction: the task's ``template``.
TRAINED_PHRASING = "template"
#: The unit every template gives its numbers in (integer centimetres).
UNIT = "cm"


class InstructionError(ValueError):
    """An instruction does not follow the task's template (or the wordings accepted) or asks for an infeasible
    specification."""


def parse_numbers(text: str) -> np.ndarray:
    """``"a,b,c"`` (spaces ignored, empty fields skipped) -> float64 values; ValueError when one is not a number.
    The one reading of the comma-separated targets and poses that parameters and the CLI take."""
    return np.array([float(v) for v in text.replace(" ", "").split(",") if v], dtype=np.float64)


@dataclass(frozen=True)
class TaskSpec:
    """One task family. Lengths in [m], ``base_link``; instructions in integer cm."""

    name: str
    #: Instruction with ``{x}``, ``{y}`` (and ``{z}``) placeholders, filled with integer centimetres.
    template: str
    spec_names: tuple[str, ...]
    spec_low: tuple[float, ...]
    spec_high: tuple[float, ...]
    #: Largest horizontal distance of the specified point from the base axis [m].
    max_radius: float
    #: Success when the final error (object in the table plane, or tool point in 3-D) is below this [m].
    success_threshold: float
    #: Object being moved ("" for reach) and its nominal start (x, y) [m] with the jitter of the 20 starts.
    object_name: str = ""
    nominal_start: tuple[float, float] = (0.27, -0.15)
    start_jitter: float = 0.015
    start_yaw_range: float = 0.0  # [rad], +- around 0
    #: (name, template) pairs: other wordings with the same placeholders that no demonstration uses (see the
    #: module doc); :meth:`parse_instruction` accepts them only with ``accept="phrasings"``.
    phrasings: tuple[tuple[str, str], ...] = ()
    #: What every wording of the task names (the object moved, "gripper" for reach): a text side that reads any
    #: wording (``slots``) is still given only instructions that name it (:meth:`check_subject`).
    subject: str = ""

    @property
    def dim(self) -> int:
        return len(self.spec_names)

    @property
    def phrasing_names(self) -> tuple[str, ...]:
        """:data:`TRAINED_PHRASING` first, then the names of :attr:`phrasings`."""
        return (TRAINED_PHRASING, *(name for name, _ in self.phrasings))

    def phrasing_template(self, phrasing: str = TRAINED_PHRASING) -> str:
        """The template of ``phrasing`` (one of :attr:`phrasing_names`); ValueError naming them otherwise."""
        if phrasing == TRAINED_PHRASING:
            return self.template
        for name, template in self.phrasings:
            if name == phrasing:
                return template
        raise ValueError(f"{self.name}: unknown phrasing {phrasing!r}; choose from {', '.join(self.phrasing_names)}")

    def check_subject(self, text: str) -> None:
        """InstructionError unless ``text`` names :attr:`subject` and no other task's object (whole words,
        case-insensitive), so an instruction for another object is refused even where the wording is free
        ("the pill bottle next to the stapler" is not the stapler task's)."""
        def names(subject: str) -> bool:
            return re.search(rf"\b{re.escape(subject)}\b", text, re.IGNORECASE) is not None

        if self.subject and not names(self.subject):
            raise InstructionError(f"{self.name}: instruction {text!r} does not name the {self.subject}")
        others = [t.subject for t in TASKS.values() if t.object_name and t.subject and t.subject != self.subject]
        named = [o for o in others if names(o)]
        if named:
            raise InstructionError(f"{self.name}: instruction {text!r} names the {named[0]}, another task's object")

    def check_named_numbers(self, named: Sequence[tuple[str, float, str]], *, instruction: str = "") -> None:
        """InstructionError unless ``named`` - each numeral of an instruction as (word before, value, token after),
        :meth:`t3dp_core.models.condition.TextConditioner.named_numbers` - is this task's specification: each of
        :attr:`spec_names` names one number, each number is followed by :data:`UNIT` or by no word (punctuation, or
        ``""``: the end, "x 31, y -4"), and the values [cm] are feasible (:meth:`check_feasible`). The check the template's
        parse makes, for a text side that reads any wording (``slots``)."""
        what = f"{self.name}: instruction {instruction!r}" if instruction else self.name
        words = [w for w, _, _ in named]
        if sorted(words) != sorted(self.spec_names):
            raise InstructionError(f"{what}: its numbers are named by {', '.join(map(repr, words)) or 'nothing'}, "
                                   f"not by {', '.join(map(repr, self.spec_names))} once each")
        for word, value, after in named:
            if after != UNIT and any(c.isalnum() for c in after):
                raise InstructionError(f"{what}: {word} {value:g} is followed by {after!r}: give the numbers in {UNIT}")
        by_name = {w: v for w, v, _ in named}
        self.check_feasible([by_name[n] / 100.0 for n in self.spec_names])

    def format_instruction(self, spec, *, phrasing: str = TRAINED_PHRASING) -> str:
        """The instruction asking for ``spec`` [m], numbers in integer cm, in ``phrasing`` (default the template)."""
        template = self.phrasing_template(phrasing)
        spec = np.asarray(spec, dtype=float).reshape(-1)
        if spec.size != self.dim:
            raise ValueError(f"{self.name}: spec must have {self.dim} values ({', '.join(self.spec_names)}), got {spec.size}")
        cm = {n: int(round(v * 100)) for n, v in zip(self.spec_names, spec)}
        return template.format(**cm)

    def _pattern(self, phrasing: str = TRAINED_PHRASING) -> re.Pattern:
        escaped = re.escape(self.phrasing_template(phrasing))
        for n in self.spec_names:
            escaped = escaped.replace(re.escape("{" + n + "}"), rf"(?P<{n}>[+-]?\d+)")
        return re.compile(r"^\s*" + escaped + r"\s*$", re.IGNORECASE)

    def parse_instruction(self, text: str, *, check_feasible: bool = True,
                          accept: Literal["template", "phrasings"] = "template") -> np.ndarray:
        """The specification [m] an instruction asks for; InstructionError naming the problem otherwise.

        ``accept="template"`` parses the template only (what the language node accepts for a bundle that reads
        only the template); ``"phrasings"`` also each of :attr:`phrasings` (the twin, judging an episode whose
        instruction a ``slots`` bundle took in another wording)."""
        if accept not in ("template", "phrasings"):
            raise ValueError(f"accept must be 'template' or 'phrasings', got {accept!r}")
        if not isinstance(text, str) or not text.strip():
            raise InstructionError(f"{self.name}: empty instruction")
        names = (TRAINED_PHRASING,) if accept == "template" else self.phrasing_names
        m = next((m for m in (self._pattern(p).match(text) for p in names) if m is not None), None)
        if m is None:
            example = self.format_instruction(np.add(self.spec_low, self.spec_high) / 2)
            which = "the template" if accept == "template" else "the template or any of the task's phrasings"
            hint = "" if accept == "template" else f" (or give the target itself as a spec '{', '.join(self.spec_names)}' [m])"
            raise InstructionError(f"{self.name}: instruction {text!r} does not follow {which}, e.g. {example!r}{hint}")
        spec = np.array([int(m.group(n)) / 100.0 for n in self.spec_names])
        if check_feasible:
            self.check_feasible(spec)
        return spec

    def parse_spec(self, text: str) -> np.ndarray:
        """``"x,y[,z]"`` [m, base_link] -> the specification (feasibility checked); InstructionError otherwise."""
        try:
            values = parse_numbers(text)
        except ValueError:
            raise InstructionError(f"spec {text!r} is not comma-separated numbers [m]") from None
        if values.size != self.dim:
            raise InstructionError(f"{self.name}: spec needs {self.dim} values ({', '.join(self.spec_names)}) [m], "
                                   f"got {text!r}")
        self.check_feasible(values)
        return values

    def resolve_target(self, *, spec: str = "", instruction: str = "") -> np.ndarray:
        """An episode's target [m]: from ``spec`` (``"x,y[,z]"``), else ``instruction`` (in the template or one of
        :attr:`phrasings`; for any other wording give ``spec``), else the first training specification;
        InstructionError when the one given is bad."""
        if spec.strip():
            return self.parse_spec(spec)
        if instruction.strip():
            return self.parse_instruction(" ".join(instruction.split()), accept="phrasings")
        return np.asarray(self.splits()["train"][0], dtype=np.float64)

    def feasible(self, spec) -> bool:
        try:
            self.check_feasible(spec)
        except InstructionError:
            return False
        return True

    def check_feasible(self, spec) -> None:
        spec = np.asarray(spec, dtype=float).reshape(-1)
        for n, v, lo, hi in zip(self.spec_names, spec, self.spec_low, self.spec_high):
            if not lo - 1e-9 <= v <= hi + 1e-9:
                raise InstructionError(
                    f"{self.name}: {n} = {v * 100:.0f} cm is outside the feasible range {lo * 100:.0f} .. {hi * 100:.0f} cm"
                )
        r = float(np.hypot(spec[0], spec[1]))
        if r > self.max_radius + 1e-9:
            raise InstructionError(f"{self.name}: the target is {r * 100:.1f} cm from the base axis; the arm reaches {self.max_radius * 100:.0f} cm")

    def candidate_grid(self) -> np.ndarray:
        """Every feasible specification on the 1 cm grid (K, dim) [m]."""
        axes = [np.arange(round(lo * 100), round(hi * 100) + 1) / 100.0 for lo, hi in zip(self.spec_low, self.spec_high)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self.dim)
        return grid[np.hypot(grid[:, 0], grid[:, 1]) <= self.max_radius + 1e-9]

    def splits(self) -> dict[str, np.ndarray]:
        """20 training, 20 held-out and 10 dev specifications, pairwise disjoint, covering the region evenly.

        ``dev`` is for every method choice (budgets, widths, new variants); ``heldout`` only for final numbers
        (``docs/results.md`` states the rule). Adding ``dev`` left ``train`` and ``heldout`` unchanged: they
        are made first, exactly as before; dev continues the farthest-point order from those 40 sites over the
        same grid, so each dev target sits in one of the largest gaps between them.

        Deterministic: 40 centroidal-Voronoi sites of the feasible 1 cm grid (k-means from a farthest-point
        start, so no bias toward the boundary), snapped to distinct grid points, then split alternately in a
        farthest-point order of the sites so both sets interleave over the whole region.
        """
        grid, _, ids = self._split_grid()
        return {name: grid[ids[name]].copy() for name in ("train", "heldout", "dev")}

    def coverage(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The training specifications of a coverage run (the paper's Table 3): ``(spec_ids, specs)``, (n,) and
        (n, dim) [m]. The held-out and dev sets stay those of :meth:`splits`.

        ``n`` <= 20: ``n`` of the 20 training specifications in their farthest-point order (from the one nearest
        their centroid), so every prefix spreads over the region and coverage 10 is a subset of coverage 20; their
        spec ids are their indices in ``splits()["train"]``. ``n`` > 20 (at most :data:`MAX_COVERAGE`): the 20, then
        ``n - 20`` more continuing the farthest-point order over the grid from the 50 specifications of every split
        (so each sits in one of the largest gaps left, and none is a held-out or dev target), spec ids 20, 21, ...
        Deterministic. Raises ``ValueError`` for ``n`` outside 1 .. MAX_COVERAGE.
        """
        if not 1 <= n <= MAX_COVERAGE:
            raise ValueError(f"{self.name}: coverage must be 1 .. {MAX_COVERAGE} training specifications, got {n}")
        grid, scaled, ids = self._split_grid()
        train = np.asarray(ids["train"])
        if n <= NUM_TRAIN:
            order = _fps(scaled[train], n)
            return np.asarray(order, dtype=np.int64), grid[train[order]].copy()
        taken = list(ids["train"]) + list(ids["heldout"]) + list(ids["dev"])
        extra = _continue_fps(scaled, taken, n - NUM_TRAIN)
        spec_ids = np.arange(n, dtype=np.int64)
        return spec_ids, np.concatenate([grid[train], grid[extra]]).copy()

    def _split_grid(self) -> tuple[np.ndarray, np.ndarray, dict[str, list[int]]]:
        """The feasible grid [m], the same scaled to equal weight per axis, and each split's grid indices."""
        grid = self.candidate_grid()
        span = np.asarray(self.spec_high) - np.asarray(self.spec_low)
        scaled = grid / span  # equal weight per axis
        k = NUM_TRAIN + NUM_HELDOUT
        sites = scaled[_fps(scaled, k)]
        for _ in range(50):
            owner = np.argmin(((scaled[:, None, :] - sites[None]) ** 2).sum(-1), axis=1)
            sites = np.stack([scaled[owner == i].mean(0) if np.any(owner == i) else sites[i] for i in range(k)])
        chosen: list[int] = []
        for site in sites:
            d = np.linalg.norm(scaled - site, axis=1)
            d[chosen] = np.inf
            chosen.append(int(np.argmin(d)))
        train, heldout = [], []
        for i, (a, b) in enumerate(_nearest_pairs(scaled[chosen])):
            first, second = sorted((a, b), key=lambda j: tuple(grid[chosen[j]]))
            (train if i % 2 == 0 else heldout).append(chosen[first])
            (heldout if i % 2 == 0 else train).append(chosen[second])
        # dev: farthest-point order continued from the 40 sites, so each dev target lies in one of the largest
        # gaps between training and held-out targets (as far from a training target as held-out ones are).
        dev = _continue_fps(scaled, train + heldout, NUM_DEV)
        return grid, scaled, {"train": train, "heldout": heldout, "dev": dev}

    def start_configurations(self, n: int = NUM_TRAIN, *, seed: int = 0) -> np.ndarray:
        """``n`` reproducible object starts (x, y, yaw) [m, m, rad] around the nominal start."""
        rng = np.random.default_rng([seed, 7919])
        xy = np.asarray(self.nominal_start) + rng.uniform(-self.start_jitter, self.start_jitter, (n, 2))
        yaw = rng.uniform(-self.start_yaw_range, self.start_yaw_range, (n, 1)) if self.start_yaw_range else np.zeros((n, 1))
        return np.concatenate([xy, yaw], axis=1)


def _nearest_pairs(points: np.ndarray) -> list[tuple[int, int]]:
    """Greedy perfect matching: repeatedly pair the two closest unmatched points (len(points) must be even)."""
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    pairs = []
    for _ in range(len(points) // 2):
        a, b = np.unravel_index(int(np.argmin(d)), d.shape)
        pairs.append((int(a), int(b)))
        d[[a, b], :] = np.inf
        d[:, [a, b]] = np.inf
    return pairs


def _continue_fps(points: np.ndarray, taken: list[int], k: int) -> list[int]:
    """``k`` more indices of ``points`` in farthest-point order from the ``taken`` ones (deterministic)."""
    dist = np.min(np.linalg.norm(points[:, None] - points[taken][None], axis=-1), axis=1)
    out: list[int] = []
    for _ in range(k):
        out.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[out[-1]], axis=1))
    return out


def _fps(points: np.ndarray, k: int) -> list[int]:
    """Farthest-point order of ``k`` points, starting nearest the centroid (deterministic)."""
    start = int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))
    return [start, *_continue_fps(points, [start], k - 1)]


def _placement_phrasings(noun: str) -> tuple[tuple[str, str], ...]:
    """The untrained phrasings of a placement task: other words, the numbers in the other order, no unit."""
    return (("reworded", f"Put the {noun} down at x {{x}} cm, y {{y}} cm."),
            ("swapped", f"Pick up the {noun} and place it at y {{y}} cm, x {{x}} cm."),
            ("terse", f"{noun} to x {{x}}, y {{y}}"))


TASKS: dict[str, TaskSpec] = {
    "move_pill_bottle": TaskSpec(
        name="move_pill_bottle",
        template="Pick up the pill bottle and place it at x {x} cm, y {y} cm.",
        spec_names=("x", "y"),
        spec_low=(0.20, -0.06),
        spec_high=(0.34, 0.16),
        max_radius=0.355,
        success_threshold=0.03,
        object_name="pill_bottle",
        phrasings=_placement_phrasings("pill bottle"),
        subject="pill bottle",
    ),
    "move_stapler": TaskSpec(
        name="move_stapler",
        template="Pick up the stapler and place it at x {x} cm, y {y} cm.",
        spec_names=("x", "y"),
        spec_low=(0.20, -0.06),
        spec_high=(0.34, 0.16),
        max_radius=0.355,
        success_threshold=0.03,
        object_name="stapler",
        start_yaw_range=0.35,
        phrasings=_placement_phrasings("stapler"),
        subject="stapler",
    ),
    "reach": TaskSpec(
        name="reach",
        template="Move the gripper to x {x} cm, y {y} cm, z {z} cm.",
        spec_names=("x", "y", "z"),
        spec_low=(0.20, -0.14, 0.03),
        spec_high=(0.34, 0.14, 0.10),
        max_radius=0.355,
        success_threshold=0.025,
        phrasings=(("reworded", "Bring the gripper to x {x} cm, y {y} cm, z {z} cm."),
                   ("swapped", "Move the gripper to z {z} cm, x {x} cm, y {y} cm."),
                   ("terse", "gripper to x {x}, y {y}, z {z}")),
        subject="gripper",
    ),
}


#: Every phrasing any task has (the CLI's choices); :meth:`TaskSpec.phrasing_names` are one task's.
PHRASINGS: tuple[str, ...] = tuple(dict.fromkeys(n for t in TASKS.values() for n in t.phrasing_names))


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    return TASKS[name]


def plot_splits(task: TaskSpec, path) -> None:
    """PNG of the training (blue) and held-out (orange) targets over the feasible region, like the paper's figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = task.splits()
    fig, ax = plt.subplots(figsize=(4.5, 4), dpi=120)
    g = task.candidate_grid()
    ax.scatter(g[:, 1] * 100, g[:, 0] * 100, s=2, c="0.85", label="feasible")
    ax.scatter(s["train"][:, 1] * 100, s["train"][:, 0] * 100, c="tab:blue", label="train (20)")
    ax.scatter(s["heldout"][:, 1] * 100, s["heldout"][:, 0] * 100, c="tab:orange", marker="s", label="held-out (20)")
    if task.object_name:
        ax.scatter([task.nominal_start[1] * 100], [task.nominal_start[0] * 100], c="k", marker="x", label="object start")
    ax.set_xlabel("y [cm] (base_link)")
    ax.set_ylabel("x [cm] (base_link)")
    ax.invert_xaxis()
    ax.set_aspect("equal")
    ax.set_title(task.name)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
