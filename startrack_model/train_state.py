"""The "train" entry of a resumable checkpoint, checked field by field against what startrack train writes
before any of it reaches the optimiser, the scheduler or a random generator: a tampered or foreign state is one
InputError naming train.<field>, never a traceback, and nothing of it is applied on the way."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from runtime.core.fields import Fields, key_field, number_problem, printable, show_number

STATE_KEYS = frozenset({"step", "options", "optimizer", "scheduler", "numpy_rng", "torch_rng", "cuda_rng",
                        "world_size"})
OPTIONAL_STATE_KEYS = frozenset({"aux_head"})  # only with options.aux_weight > 0
ADAM_NUMBERS = ("lr", "betas", "eps", "weight_decay", "initial_lr")  # initial_lr: set by the LambdaLR
ADAM_STATE_KEYS = frozenset({"step", "exp_avg", "exp_avg_sq"})
STEP_DTYPES = (torch.float32, torch.float64)
SCHEDULER_REQUIRED = frozenset({"base_lrs", "last_epoch", "_step_count", "_last_lr", "lr_lambdas"})
SCHEDULER_LEGACY = {"verbose": False}  # written by older torch versions; any bool
CUDA_RNG_BYTES = 16  # torch.cuda.get_rng_state: the Philox seed and offset, 8 bytes each
MAX_NUMBER = 1e30  # a learning rate, moment or weight far beyond this is no state a run reaches
MAX_WORLD = 1 << 16


@dataclass(frozen=True)
class Range:
    """An interval of numbers; None leaves that side open-ended, open_lo / open_hi exclude the bound."""

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False
    open_hi: bool = False

    def __contains__(self, x) -> bool:
        return ((self.lo is None or (x > self.lo if self.open_lo else x >= self.lo))
                and (self.hi is None or (x < self.hi if self.open_hi else x <= self.hi)))

    def __str__(self) -> str:
        if self.lo is None and self.hi is None:
            return "of any size"
        if self.hi is None:
            return f"{'>' if self.open_lo else '>='} {self.lo:g}"
        if self.lo is None:
            return f"{'<' if self.open_hi else '<='} {self.hi:g}"
        return f"in {'(' if self.open_lo else '['}{self.lo:g}, {self.hi:g}{')' if self.open_hi else ']'}"


class StateFields(Fields):
    """Fields of a torch-pickled state: mappings with keys of any type, numbers, tensors of a given shape."""

    def mapping(self, v, field: str) -> dict:
        if not isinstance(v, dict):
            self.fail(field, f"expected a mapping, got {type(v).__name__}")
        return v

    def keys(self, v, field: str, required: frozenset | set, optional: frozenset | set = frozenset()) -> dict:
        """v as a mapping holding every required key, and no key beyond required | optional."""
        v = self.mapping(v, field)
        for key in sorted(required - set(v), key=str):
            self.fail(f"{field}.{key_field(key)}", "missing")
        for key in sorted((k for k in v if k not in required and k not in optional), key=str):
            self.fail(f"{field}.{key_field(key)}", "unknown field")
        return v

    def list_of(self, v, field: str, length: int, what: str) -> list:
        """v as a list of exactly `length` entries (what names them in the message)."""
        if not isinstance(v, list) or len(v) != length:
            got = f"a list of {len(v)}" if isinstance(v, list) else type(v).__name__
            self.fail(field, f"expected a list of {length} {what}, got {got}")
        return v

    def number(self, v, field: str, allowed: Range = Range()) -> float:
        """A finite int or float (never a bool, a string or a tensor) of magnitude <= MAX_NUMBER, in allowed."""
        problem = number_problem(v, MAX_NUMBER)
        if problem:
            self.fail(field, f"expected a number {allowed}: {problem}")
        if v not in allowed:
            self.fail(field, f"must be {allowed}, got {show_number(v)}")
        return v

    def within(self, v: int, field: str, allowed: Range) -> int:
        if v not in allowed:
            self.fail(field, f"must be {allowed}, got {show_number(v)}")
        return v

    def tensor(self, v, field: str, shape, dtype: torch.dtype, allowed: Range | None = None,
               of: str = "") -> torch.Tensor:
        """A dense tensor of exactly shape and dtype (those of the parameter named `of`, if given); a floating
        one finite and, with allowed, at least its lower bound."""
        if not isinstance(v, torch.Tensor):
            self.fail(field, f"expected a tensor, got {type(v).__name__}")
        if v.layout != torch.strided:
            self.fail(field, f"expected a dense tensor, got layout {v.layout}")
        of = f" (that of {of})" if of else ""
        if v.shape != shape:
            self.fail(field, f"expected shape {list(shape)}{of}, got {list(v.shape)}")
        if v.dtype != dtype:
            self.fail(field, f"expected dtype {dtype}{of}, got {v.dtype}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            self.fail(field, "contains NaN or inf")
        if allowed is not None and allowed.lo is not None and v.numel() and not bool((v >= allowed.lo).all()):
            self.fail(field, f"holds a value below {allowed.lo:g}")
        return v


def check_train_keys(path, state) -> dict:
    """state as a mapping of exactly the keys startrack train writes (aux_head optional) -> state."""
    return StateFields(path).keys(state, "train", STATE_KEYS, OPTIONAL_STATE_KEYS)


def check_options(path, raw, cls, ranges: dict[str, Range], field: str = "train.options") -> dict:
    """raw as the dataclass cls's fields: a mapping of some of its field names (the others keep their defaults)
    to values of the types cls declares (a float field also takes an int, a tuple field a list), and numbers
    within ranges -> raw."""
    f = StateFields(path)
    raw = f.keys(raw, field, frozenset(), {x.name for x in dataclasses.fields(cls)})
    hints = typing.get_type_hints(cls)
    for name, value in raw.items():
        _check_typed(f, value, f"{field}.{name}", hints[name], ranges.get(name))
    return raw


def _check_typed(f: StateFields, value, field: str, hint, allowed: Range | None) -> None:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return
        (inner,) = [a for a in args if a is not type(None)]
        _check_typed(f, value, field, inner, allowed)
    elif origin is tuple:
        if not isinstance(value, (list, tuple)):
            f.fail(field, f"expected a list, got {type(value).__name__}")
        for i, item in enumerate(value):
            _check_typed(f, item, f"{field}[{i}]", args[0], allowed)
    elif hint is bool:
        f.boolean(value, field)
    elif hint is int:
        f.within(f.integer(value, field), field, allowed or Range())
    elif hint is float:
        f.number(value, field, allowed or Range())
    elif hint is str:
        f.string(value, field)
    else:
        raise TypeError(f"{field}: no check for the declared type {hint}")


def check_train_state(path, state: dict, *, params: list[tuple[str, torch.Tensor]],
                      aux_head: dict[str, torch.Tensor] | None, steps: int) -> None:
    """Every field of state (its keys from check_train_keys, its options from check_options) as startrack train
    writes it for a run of `steps` steps whose AdamW holds params (name, parameter or meta tensor, in order) and,
    with aux_head (the expected state dict), the auxiliary head's weights. Raises InputError naming the field;
    changes nothing, not even a random generator's state."""
    f = StateFields(path)
    step = f.within(f.integer(state["step"], "train.step"), "train.step", Range(0))
    if step > steps:
        f.fail("train.step", f"{step} is beyond the run's train.options.steps ({steps})")
    world = f.within(f.integer(state["world_size"], "train.world_size"), "train.world_size", Range(1, MAX_WORLD))
    _check_aux_head(f, state.get("aux_head"), aux_head)  # first: a missing head also changes the AdamW's params
    _check_optimizer(f, state["optimizer"], params, step)
    _check_scheduler(f, state["scheduler"], step)
    _check_rngs(f, state, world)


@lru_cache(maxsize=1)
def _reference() -> tuple[dict, dict]:
    """(the hyperparameter flags of an AdamW built as startrack train builds it, a LambdaLR's state dict)."""
    optimizer = torch.optim.AdamW([torch.zeros(1, requires_grad=True)], lr=1.0, weight_decay=0.0)
    flags = {k: v for k, v in optimizer.defaults.items() if k not in ADAM_NUMBERS}
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    return flags, scheduler.state_dict()


def _check_optimizer(f: StateFields, raw, params: list[tuple[str, torch.Tensor]], step: int) -> None:
    """optimizer.state_dict() of one AdamW group over params: hyperparameters, ids 0..N-1, per-id moments."""
    opt = f.keys(raw, "train.optimizer", frozenset({"state", "param_groups"}))
    groups = f.list_of(opt["param_groups"], "train.optimizer.param_groups", 1, "parameter group")
    _check_group(f, groups[0], "train.optimizer.param_groups[0]", len(params))
    state = f.mapping(opt["state"], "train.optimizer.state")
    for key, entry in state.items():
        field = f"train.optimizer.state.{key_field(key)}"
        if isinstance(key, bool) or not isinstance(key, int) or not 0 <= key < len(params):
            f.fail(field, f"not the id of a trainable parameter (0..{len(params) - 1})")
        _check_moments(f, entry, field, params[key], step)


def _check_group(f: StateFields, raw, field: str, count: int) -> None:
    flags, _ = _reference()
    group = f.keys(raw, field, frozenset(ADAM_NUMBERS) | {"params"}, set(flags))
    for name in ("lr", "weight_decay"):
        f.number(group[name], f"{field}.{name}", Range(0))
    for name in ("eps", "initial_lr"):
        f.number(group[name], f"{field}.{name}", Range(0, open_lo=True))
    betas = group["betas"]
    if not isinstance(betas, (tuple, list)) or len(betas) != 2:
        f.fail(f"{field}.betas", f"expected two numbers in [0, 1), got {betas!r:.40}")
    for i, beta in enumerate(betas):
        f.number(beta, f"{field}.betas[{i}]", Range(0, 1, open_hi=True))
    for name in sorted(set(group) & set(flags)):
        value = group[name]
        if type(value) is not type(flags[name]) or value != flags[name]:
            f.fail(f"{field}.{name}", f"expected {flags[name]} (startrack train's AdamW), got {value!r:.40}")
    ids = group["params"]
    if not (isinstance(ids, list) and all(type(i) is int for i in ids) and ids == list(range(count))):
        f.fail(f"{field}.params", f"expected the ids 0..{count - 1} of the {count} trainable parameters in order")


def _check_moments(f: StateFields, raw, field: str, param: tuple[str, torch.Tensor], step: int) -> None:
    """One parameter's AdamW state: its step count (a dense scalar tensor of torch's scalar dtype, float64 only
    under torch.set_default_dtype(float64), holding a whole number <= the run's step) and both moments of the
    parameter's shape and dtype, the second one >= 0."""
    name, p = param
    entry = f.keys(raw, field, ADAM_STATE_KEYS)
    count = entry["step"]
    if (not isinstance(count, torch.Tensor) or count.layout != torch.strided or count.shape != ()
            or count.dtype not in STEP_DTYPES):
        f.fail(f"{field}.step", f"expected a float32 or float64 scalar tensor, got {_describe(count)}")
    value = float(count)
    if not (math.isfinite(value) and value == int(value) and 0 <= value <= step):
        f.fail(f"{field}.step", f"expected a whole number in [0, {step}] (train.step), got {value:g}")
    f.tensor(entry["exp_avg"], f"{field}.exp_avg", p.shape, p.dtype, of=name)
    f.tensor(entry["exp_avg_sq"], f"{field}.exp_avg_sq", p.shape, p.dtype, Range(0), of=name)


def _check_scheduler(f: StateFields, raw, step: int) -> None:
    """LambdaLR.state_dict() of a run at `step`: one base and last lr, last_epoch == step, no lambda state."""
    _, reference = _reference()
    extra = set(reference) - SCHEDULER_REQUIRED
    sched = f.keys(raw, "train.scheduler", SCHEDULER_REQUIRED, extra | set(SCHEDULER_LEGACY))
    for name in ("base_lrs", "_last_lr"):
        values = f.list_of(sched[name], f"train.scheduler.{name}", 1, "learning rate")
        f.number(values[0], f"train.scheduler.{name}[0]", Range(0, open_lo=name == "base_lrs"))
    epoch = f.integer(sched["last_epoch"], "train.scheduler.last_epoch")
    if epoch != step:
        f.fail("train.scheduler.last_epoch", f"expected the step {step} (train.step), got {show_number(epoch)}")
    f.within(f.integer(sched["_step_count"], "train.scheduler._step_count"), "train.scheduler._step_count", Range(1))
    if f.list_of(sched["lr_lambdas"], "train.scheduler.lr_lambdas", 1, "entry")[0] is not None:
        f.fail("train.scheduler.lr_lambdas[0]", "expected None (startrack train's schedule is a plain function)")
    for name in sorted(set(sched) - SCHEDULER_REQUIRED):
        f.boolean(sched[name], f"train.scheduler.{name}")


def _check_rngs(f: StateFields, state: dict, world: int) -> None:
    """One numpy, torch and CUDA (or None) random state per process, each one its generator accepts."""
    for key in ("numpy_rng", "torch_rng", "cuda_rng"):
        f.list_of(state[key], f"train.{key}", world, "states (one per process, train.world_size)")
    for rank in range(world):
        _check_numpy_rng(f, state["numpy_rng"][rank], f"train.numpy_rng[{rank}]")
        _check_torch_rng(f, state["torch_rng"][rank], f"train.torch_rng[{rank}]")
        if state["cuda_rng"][rank] is not None:
            _check_cuda_rng(f, state["cuda_rng"][rank], f"train.cuda_rng[{rank}]")


def _check_numpy_rng(f: StateFields, raw, field: str) -> None:
    """np.random.default_rng().bit_generator.state: PCG64's 128-bit state and odd increment, its buffered
    32 bits; then set on a throwaway generator, which must take it."""
    reference = np.random.default_rng(0).bit_generator.state
    state = f.keys(raw, field, frozenset(reference))
    if not isinstance(state["bit_generator"], str) or state["bit_generator"] != reference["bit_generator"]:
        f.fail(f"{field}.bit_generator", f"expected {reference['bit_generator']!r}, got {state['bit_generator']!r:.40}")
    inner = f.keys(state["state"], f"{field}.state", frozenset(reference["state"]))
    for name in sorted(inner):
        f.integer(inner[name], f"{field}.state.{name}", 0, (1 << 128) - 1)
    if inner["inc"] % 2 == 0:
        f.fail(f"{field}.state.inc", "expected an odd integer (PCG64's increment)")
    f.integer(state["has_uint32"], f"{field}.has_uint32", 0, 1)
    f.integer(state["uinteger"], f"{field}.uinteger", 0, (1 << 32) - 1)
    generator = np.random.PCG64(0)
    try:
        generator.state = raw
    except (TypeError, ValueError, KeyError, OverflowError) as e:
        f.fail(field, f"numpy refuses it ({_first_line(e)})")


def _check_torch_rng(f: StateFields, raw, field: str) -> None:
    """torch.get_rng_state(): uint8 bytes of the CPU generator's length, set on a throwaway torch.Generator."""
    f.tensor(raw, field, torch.Generator().get_state().shape, torch.uint8)
    _contiguous(f, raw, field)
    try:
        torch.Generator().set_state(raw)
    except (RuntimeError, TypeError, ValueError) as e:
        f.fail(field, f"torch refuses it ({_first_line(e)})")


def _check_cuda_rng(f: StateFields, raw, field: str) -> None:
    """torch.cuda.get_rng_state(): 16 uint8 bytes, a Philox offset that is a multiple of 4; where a GPU is
    present, also set on a throwaway CUDA generator."""
    f.tensor(raw, field, (CUDA_RNG_BYTES,), torch.uint8)
    _contiguous(f, raw, field)
    offset = int.from_bytes(bytes(raw[8:].tolist()), "little", signed=True)
    if offset % 4:
        f.fail(field, f"Philox offset {offset} is not a multiple of 4")
    if torch.cuda.is_available():
        try:
            torch.Generator(device="cuda").set_state(raw)
        except (RuntimeError, TypeError, ValueError) as e:
            f.fail(field, f"torch refuses it ({_first_line(e)})")


def _check_aux_head(f: StateFields, raw, expected: dict[str, torch.Tensor] | None) -> None:
    """The auxiliary head's weights, present exactly when the options train one, of its shapes and dtypes."""
    if expected is None:
        if raw is not None:
            f.fail("train.aux_head", "present, but train.options.aux_weight is 0 (no auxiliary head is trained)")
        return
    if raw is None:
        f.fail("train.aux_head", "missing (train.options.aux_weight > 0 trains an auxiliary head)")
    raw = f.keys(raw, "train.aux_head", frozenset(expected))
    for name, ref in expected.items():
        f.tensor(raw[name], f"train.aux_head.{name}", ref.shape, ref.dtype)


def _contiguous(f: StateFields, t: torch.Tensor, field: str) -> None:
    """A generator reads a state's bytes in order: a strided view of other bytes is no state torch writes."""
    if not t.is_contiguous():
        f.fail(field, "expected contiguous bytes, got a strided view")


def _first_line(e: Exception) -> str:
    lines = str(e).splitlines()
    return printable(lines[0][:120]) if lines else type(e).__name__


def _describe(v) -> str:
    if isinstance(v, torch.Tensor):
        return f"a {v.dtype} tensor of shape {list(v.shape)}"
    return type(v).__name__
