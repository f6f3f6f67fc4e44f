"""The DA-CoT record (docs/method.md §5): four thoughts as numbers, as a fixed vector, and as text.

Thoughts, all in the camera frame (OpenCV axes, metres, radians):
- c1 ``centroid``: metric centroid of the task-relevant object (3).
- c2 ``contact_offset``: grasp contact point minus the c1 centroid (3); ``approach_normal``: unit approach
  direction (3).
- c3 signed relations (3 each): ``object_to_target`` = place target minus object centroid;
  ``object_to_table`` = table surface point below the object minus the object's bottom point.
- c4 waypoints (6 each) ``pre_grasp``, ``grasp``, ``retract``: [dx, dy, dz, drx, dry, drz] end-effector deltas.

Datasets store ``observation.dacot`` (D,) float32 and ``observation.dacot_valid`` (D,) bool in the order of
:data:`FIELDS`; text is rendered from them on the fly and never stored. A field is valid only when all its
entries are valid; invalid fields, and the fields of thoughts removed by an ablation, are left out of the text.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Field:
    name: str  # attribute of DaCoT
    thought: str  # "c1".."c4"
    start: int  # slice of the DA-CoT vector
    size: int
    label: str  # text label
    unit: str  # " m" after metric vectors, "" otherwise
    bracket: str  # "()" for points and directions, "[]" for 6-DoF deltas

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.size)


def _layout(specs: list[tuple[str, str, int, str, str, str]]) -> tuple[Field, ...]:
    fields, start = [], 0
    for name, thought, size, label, unit, bracket in specs:
        fields.append(Field(name, thought, start, size, label, unit, bracket))
        start += size
    return tuple(fields)


FIELDS: tuple[Field, ...] = _layout(
    [
        ("centroid", "c1", 3, "target centroid", " m", "()"),
        ("contact_offset", "c2", 3, "contact offset", " m", "()"),
        ("approach_normal", "c2", 3, "approach normal", "", "()"),
        ("object_to_target", "c3", 3, "object to target", " m", "()"),
        ("object_to_table", "c3", 3, "object to table", " m", "()"),
        ("pre_grasp", "c4", 6, "pre-grasp", "", "[]"),
        ("grasp", "c4", 6, "grasp", "", "[]"),
        ("retract", "c4", 6, "retract", "", "[]"),
    ]
)
FIELD_BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}
SLICES: dict[str, slice] = {f.name: f.slice for f in FIELDS}
DACOT_DIM: int = sum(f.size for f in FIELDS)  # 33
THOUGHTS: tuple[str, ...] = ("c1", "c2", "c3", "c4")
RELATIONS: tuple[str, ...] = ("object_to_target", "object_to_table")
WAYPOINTS: tuple[str, ...] = ("pre_grasp", "grasp", "retract")
# Decimals of the text: 2 -> centimetre resolution on metres, 0.01 rad on rotations.
DEFAULT_DECIMALS: int = 2
THOUGHT_SEP = "; "  # between thoughts
FIELD_SEP = ", "  # between fields of one thought
WAYPOINT_PREFIX = "waypoints: "  # the c4 clause starts with it


@dataclass
class DaCoT:
    """One DA-CoT record; ``None`` marks an invalid (or absent) field."""

    centroid: tuple[float, ...] | None = None
    contact_offset: tuple[float, ...] | None = None
    approach_normal: tuple[float, ...] | None = None
    object_to_target: tuple[float, ...] | None = None
    object_to_table: tuple[float, ...] | None = None
    pre_grasp: tuple[float, ...] | None = None
    grasp: tuple[float, ...] | None = None
    retract: tuple[float, ...] | None = None

    def to_vector(self) -> tuple[np.ndarray, np.ndarray]:
        """-> (D,) float32 values (0 where invalid), (D,) bool validity."""
        vec = np.zeros(DACOT_DIM, np.float32)
        valid = np.zeros(DACOT_DIM, bool)
        for f in FIELDS:
            value = getattr(self, f.name)
            if value is None:
                continue
            if len(value) != f.size:
                raise ValueError(f"DaCoT.{f.name} needs {f.size} numbers, got {len(value)}: {value}")
            vec[f.slice] = value
            valid[f.slice] = np.isfinite(vec[f.slice]).all()
        return vec, valid

    @classmethod
    def from_vector(cls, vector, valid=None) -> DaCoT:
        """(D,) values and optional (D,) validity (all valid when None) -> record."""
        vec = np.asarray(vector, np.float64).reshape(-1)
        ok = np.ones(DACOT_DIM, bool) if valid is None else np.asarray(valid, bool).reshape(-1)
        if vec.shape[0] != DACOT_DIM or ok.shape[0] != DACOT_DIM:
            raise ValueError(
                f"observation.dacot must have {DACOT_DIM} entries, got {vec.shape[0]} / {ok.shape[0]}"
            )
        values = {}
        for f in FIELDS:
            part = vec[f.slice]
            good = bool(ok[f.slice].all() and np.isfinite(part).all())
            values[f.name] = tuple(float(x) for x in part) if good else None
        return cls(**values)


def in_frame(vectors: np.ndarray, target_from_source: np.ndarray) -> np.ndarray:
    """DA-CoT vectors (T, D) of one camera's frame in another's: ``target_from_source`` (T, 4, 4) or (4, 4)
    per frame. The centroid is a point (R c + t); every other field is a vector or, for a waypoint's
    rotation ``rotvec(R_w R_t^T)``, the axis of a rotation in the camera frame, which turns with the frame
    (rotvec(Q R_w R_t^T Q^T) = Q rotvec(R_w R_t^T)): R x for each of their 3-vectors. Validity does not
    change."""
    vectors = np.asarray(vectors, np.float64)
    T = np.broadcast_to(np.asarray(target_from_source, np.float64), (len(vectors), 4, 4))
    R, t = T[:, :3, :3], T[:, :3, 3]
    blocks = vectors.reshape(len(vectors), -1, 3)  # every field is a whole number of 3-vectors
    out = np.einsum("tij,tkj->tki", R, blocks)
    c = SLICES["centroid"].start // 3
    out[:, c] += t
    return out.reshape(vectors.shape)


def _fmt(x: float, decimals: int) -> str:
    text = f"{x:.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text  # no "-0.00"


def _field_text(f: Field, value, decimals: int) -> str:
    numbers = ", ".join(_fmt(v, decimals) for v in value)
    return f"{f.label}: {f.bracket[0]}{numbers}{f.bracket[1]}{f.unit}"


def render(record: DaCoT, thoughts=THOUGHTS, decimals: int = DEFAULT_DECIMALS) -> str:
    """Deterministic paper-style text, e.g. "target centroid: (0.15, -0.08, 0.42) m; ...".

    Only valid fields of the thoughts in ``thoughts`` appear; the text ends with "." when non-empty.
    """
    unknown = set(thoughts) - set(THOUGHTS)
    if unknown:
        raise ValueError(
            f"reasoning.thoughts has unknown entries {sorted(unknown)}; use a subset of {THOUGHTS}"
        )
    clauses = []
    for thought in THOUGHTS:
        if thought not in thoughts:
            continue
        parts = [
            _field_text(f, getattr(record, f.name), decimals)
            for f in FIELDS
            if f.thought == thought and getattr(record, f.name) is not None
        ]
        if parts:
            prefix = WAYPOINT_PREFIX if thought == "c4" else ""
            clauses.append(prefix + FIELD_SEP.join(parts))
    return THOUGHT_SEP.join(clauses) + "." if clauses else ""


def render_text(vector, valid=None, thoughts=THOUGHTS, decimals: int = DEFAULT_DECIMALS) -> str:
    """(D,) DA-CoT vector + validity -> text (the processor's path from a dataset row)."""
    return render(DaCoT.from_vector(vector, valid), thoughts, decimals)


def render_batch(vectors, valids, thoughts=THOUGHTS, decimals: int = DEFAULT_DECIMALS) -> list[str]:
    """(B, D) vectors, (B, D) validity (tensors or arrays) -> B texts."""
    vectors = np.asarray(vectors.detach().cpu() if hasattr(vectors, "detach") else vectors)
    valids = np.asarray(valids.detach().cpu() if hasattr(valids, "detach") else valids)
    return [render_text(v, m, thoughts, decimals) for v, m in zip(vectors, valids, strict=True)]


_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


@dataclass
class ParseResult:
    record: DaCoT
    failed: list[str] = field(
        default_factory=list
    )  # fields whose label was found but the numbers were not readable
    missing: list[str] = field(default_factory=list)  # fields whose label never appears


def parse(text: str) -> ParseResult:
    """Generated text -> record; never raises. Each field is searched by its label independently."""
    values, failed, missing = {}, [], []
    text = text if isinstance(text, str) else ""
    for f in FIELDS:
        # "grasp" must not match inside "pre-grasp": the label starts the text or follows a separator/space.
        pattern = r"(?:^|[\s;,:])" + re.escape(f.label) + r"\s*:\s*[\(\[]([^\)\]]*)[\)\]]"
        match = re.search(pattern, text)
        if match is None:
            (failed if re.search(rf"(?:^|[\s;,:]){re.escape(f.label)}\s*:", text) else missing).append(f.name)
            continue
        numbers = [s.strip() for s in match.group(1).split(",")]
        try:
            parsed = tuple(float(s) for s in numbers if re.fullmatch(_NUMBER, s))
        except ValueError:
            parsed = ()
        if len(parsed) != f.size or len(numbers) != f.size or not all(math.isfinite(x) for x in parsed):
            failed.append(f.name)
            continue
        values[f.name] = parsed
    return ParseResult(DaCoT(**values), failed, missing)


# ---- accuracy metrics (docs/method.md §8: median c1 2.3 cm, c2 1.8 cm, c4 3.1 cm; Pearson 0.71) -------------


def _dist_cm(a, b) -> float:
    if a is None or b is None:
        return math.nan
    return float(np.linalg.norm(np.asarray(a[:3], np.float64) - np.asarray(b[:3], np.float64)) * 100.0)


def thought_errors(pred: DaCoT, true: DaCoT) -> dict[str, float]:
    """Per-thought position errors in centimetres; NaN where either side lacks the field.

    c1: centroid distance. c2: contact point (centroid + offset) distance. c4: mean over the three
    waypoints of the distance between their translation parts.
    """
    c2 = math.nan
    if None not in (pred.centroid, pred.contact_offset, true.centroid, true.contact_offset):
        c2 = _dist_cm(np.add(pred.centroid, pred.contact_offset), np.add(true.centroid, true.contact_offset))
    waypoint = [_dist_cm(getattr(pred, w), getattr(true, w)) for w in WAYPOINTS]
    c4 = math.nan if any(math.isnan(e) for e in waypoint) else float(np.mean(waypoint))
    return {"c1_cm": _dist_cm(pred.centroid, true.centroid), "c2_cm": c2, "c4_cm": c4}


def composite_accuracy(errors: dict[str, float], scale_cm: float = 5.0) -> float:
    """Decision: mean over the available thoughts of exp(-error / scale_cm), in (0, 1]; 0 when none.

    5 cm is the paper's failure threshold on c1 (docs/method.md §8); a missing thought counts as 0 accuracy.
    """
    scores = [0.0 if math.isnan(e) else math.exp(-e / scale_cm) for e in errors.values()]
    return float(np.mean(scores)) if scores else 0.0


def median_errors(rows: list[dict[str, float]]) -> dict[str, float]:
    """Medians over a set of :func:`thought_errors` rows, ignoring NaN; also the count used per key."""
    out = {}
    for key in ("c1_cm", "c2_cm", "c4_cm"):
        vals = np.array([r[key] for r in rows if not math.isnan(r[key])], np.float64)
        out[f"median_{key}"] = float(np.median(vals)) if vals.size else math.nan
        out[f"n_{key}"] = int(vals.size)
    return out


def pearson(x, y) -> float:
    """Pearson correlation of two equal-length sequences; NaN when either has zero variance."""
    a, b = np.asarray(x, np.float64).reshape(-1), np.asarray(y, np.float64).reshape(-1)
    if a.shape != b.shape or a.size < 2:
        raise ValueError(f"pearson needs two sequences of equal length >= 2, got {a.size} and {b.size}")
    a, b = a - a.mean(), b - b.mean()
    denom = math.sqrt(float((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / denom) if denom > 0 else math.nan
