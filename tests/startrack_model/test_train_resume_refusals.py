"""`startrack train --resume` on a tampered training state: every field of the "train" entry (step, options,
optimiser, scheduler, random states, world size, auxiliary head) is checked before any of it is applied, so a
bad one is one InputError naming train.<field> and the file, and the file is left as it was. A fuzz test holds
the reader to that: a mutated state is accepted or refused in one line, never any other exception."""

from __future__ import annotations

import copy
import math
import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_train import SIX_CAMS, data, one_thread  # noqa: F401 - fixtures

from runtime.cli.main import main
from runtime.core.errors import InputError
from startrack_model.checkpoint import load_checkpoint
from startrack_model.train import TrainOptions, read_train_state, train

EXAMPLES = int(os.environ.get("STARTRACK_FUZZ_EXAMPLES", "120"))
FUZZ = settings(derandomize=True, deadline=None, max_examples=EXAMPLES, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SAVED = TrainOptions(steps=1, lr=1e-3, bf16=False, clip_len=1)


@pytest.fixture(scope="module")
def genuine(data, tmp_path_factory):  # noqa: F811
    """A one-step training checkpoint as startrack train writes it."""
    out = tmp_path_factory.mktemp("genuine") / "run.pt"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(data=data, out=out, config=SIX_CAMS, options=SAVED, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out


def tampered(genuine, tmp_path, change) -> tuple:
    """genuine's checkpoint with change(obj) applied, written to tmp_path -> (path, its bytes)."""
    obj = torch.load(genuine, weights_only=True)
    change(obj)
    path = tmp_path / "tampered.pt"
    torch.save(obj, path)
    return path, path.read_bytes()


def at(*keys):
    """A change that sets obj["train"][keys[0]]...[keys[-2]] to keys[-1]."""
    *where, value = keys

    def change(obj):
        node = obj["train"]
        for key in where[:-1]:
            node = node[key]
        node[where[-1]] = value(node[where[-1]]) if callable(value) else value

    return change


def drop(*keys):
    def change(obj):
        node = obj["train"]
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]

    return change


def numpy_state(**changes):
    return lambda s: dict(s, **changes)


def shift_ids(ids):
    return [ids[1], ids[0], *ids[2:]]


TAMPERINGS = {
    "empty optimiser state": (at("optimizer", {}), "train.optimizer.param_groups"),
    "step a string": (at("step", "3"), "train.step"),
    "negative step": (at("step", -1), "train.step"),
    "step a bool": (at("step", True), "train.step"),
    "step beyond the run's steps": (at("step", 2), "train.step"),
    "numpy state with a string increment": (at("numpy_rng", 0, "state", "inc", "x"), "train.numpy_rng[0].state.inc"),
    "numpy state of another generator": (at("numpy_rng", 0, numpy_state(bit_generator="MT19937")),
                                         "train.numpy_rng[0].bit_generator"),
    "numpy state as np.random.get_state's tuple": (at("numpy_rng", 0, ("MT19937", [0] * 624, 0, 0, 0.0)),
                                                   "train.numpy_rng[0]"),
    "numpy state of no process": (at("numpy_rng", []), "train.numpy_rng"),
    "invalid torch state": (at("torch_rng", 0, torch.zeros_like), "train.torch_rng[0]"),
    "truncated torch state": (at("torch_rng", 0, lambda t: t[:100].clone()), "train.torch_rng[0]"),
    "torch state of floats": (at("torch_rng", 0, lambda t: t.float()), "train.torch_rng[0]"),
    "torch state as a strided view": (at("torch_rng", 0, lambda t: torch.stack([t, t], 1).reshape(-1)[::2]),
                                      "train.torch_rng[0]"),
    "cuda state not a tensor": (at("cuda_rng", 0, "x"), "train.cuda_rng[0]"),
    "option of the wrong type": (at("options", "lr", "0.001"), "train.options.lr"),
    "option out of range": (at("options", "p_drop", 1.5), "train.options.p_drop"),
    "integer option a float": (at("options", "clip_len", 1.0), "train.options.clip_len"),
    "bf16 a string": (at("options", "bf16", "yes"), "train.options.bf16"),
    "unknown freeze group": (at("options", "freeze", ["wheels"]), "train.options.freeze[0]"),
    "feature cache path with a NUL byte": (at("options", "feature_cache", "cache\0dir"), "train.options.feature_cache"),
    "unknown sampling": (at("options", "sampling", "balanced"), "train.options.sampling"),
    "unknown decode": (at("options", "decode", "fast"), "train.options.decode"),
    "decode not a string": (at("options", "decode", 2), "train.options.decode"),
    "missing scheduler": (drop("scheduler"), "train.scheduler"),
    "scheduler epoch a string": (at("scheduler", "last_epoch", "1"), "train.scheduler.last_epoch"),
    "scheduler behind the step": (at("scheduler", "last_epoch", 0), "train.scheduler.last_epoch"),
    "no parameter group": (at("optimizer", "param_groups", []), "train.optimizer.param_groups"),
    "parameter ids out of order": (at("optimizer", "param_groups", 0, "params", shift_ids),
                                   "train.optimizer.param_groups[0].params"),
    "lr not finite": (at("optimizer", "param_groups", 0, "lr", math.nan), "train.optimizer.param_groups[0].lr"),
    "betas a string": (at("optimizer", "param_groups", 0, "betas", "0.9"), "train.optimizer.param_groups[0].betas"),
    "amsgrad switched on": (at("optimizer", "param_groups", 0, "amsgrad", True),
                            "train.optimizer.param_groups[0].amsgrad"),
    "moment of the wrong shape": (at("optimizer", "state", 0, "exp_avg", torch.zeros(3)),
                                  "train.optimizer.state.0.exp_avg"),
    "negative second moment": (at("optimizer", "state", 0, "exp_avg_sq", lambda t: -torch.ones_like(t)),
                               "train.optimizer.state.0.exp_avg_sq"),
    "moment in float64": (at("optimizer", "state", 0, "exp_avg", lambda t: t.double()),
                          "train.optimizer.state.0.exp_avg"),
    "state of no parameter": (at("optimizer", "state", 999, {}), "train.optimizer.state.999"),
    "parameter step beyond the run": (at("optimizer", "state", 0, "step", torch.tensor(5.0)),
                                      "train.optimizer.state.0.step"),
    "world size a bool": (at("world_size", True), "train.world_size"),
    "auxiliary head missing": (at("options", "aux_weight", 1.0), "train.aux_head"),
    "unknown training field": (at("extra", 1), "train.extra"),
    "train not a mapping": (lambda obj: obj.update(train=[obj["train"]["step"]]), "train"),
}


# What the issue names, each refused by the resume itself: those go through train(), the rest to the reader alone.
THROUGH_TRAIN = ("empty optimiser state", "step a string", "negative step", "numpy state with a string increment",
                 "invalid torch state", "option of the wrong type", "missing scheduler", "train not a mapping")


@pytest.fixture(scope="module")
def reader_inputs(genuine):
    """(path, the model, the genuine "train" entry) for read_train_state."""
    return genuine, load_checkpoint(genuine)[0], torch.load(genuine, weights_only=True)["train"]


def refusal(path, run) -> InputError:
    """The InputError run() raises, checked to be one printable line naming path."""
    with pytest.raises(InputError) as e:
        run()
    message = str(e.value)
    assert "\n" not in message and message.isprintable() and message.startswith(f"{path}: {e.value.field}: ")
    return e.value


@pytest.mark.parametrize("name", sorted(TAMPERINGS))
def test_a_tampered_state_is_refused_by_the_reader_naming_the_field(reader_inputs, name):
    path, model, state = reader_inputs
    change, field = TAMPERINGS[name]
    obj = {"train": copy.deepcopy(state)}
    change(obj)
    assert refusal(path, lambda: read_train_state(path, obj["train"], model)).field == field


@pytest.mark.parametrize("name", THROUGH_TRAIN)
def test_a_resume_of_a_tampered_state_is_one_line_and_the_file_stays(data, genuine, tmp_path, name):  # noqa: F811
    change, field = TAMPERINGS[name]
    path, before = tampered(genuine, tmp_path, change)
    error = refusal(path, lambda: train(data=data, out=path, options=TrainOptions(steps=1), resume=True,
                                        progress=False))
    assert error.field == field
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]


def test_a_training_state_that_is_not_a_mapping_says_what_it_is(reader_inputs):
    path, model, _ = reader_inputs
    error = refusal(path, lambda: read_train_state(path, [1], model))
    assert (error.field, error.problem) == ("train", "expected a mapping, got list")


def test_the_command_refuses_an_empty_optimiser_state_in_one_line_and_writes_nothing(data, genuine,  # noqa: F811
                                                                                      tmp_path):
    path, before = tampered(genuine, tmp_path, at("optimizer", {}))
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--out", str(path), "--resume",
                                  "--steps", "2", "--threads", "1"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.stderr == f"error: {path}: train.optimizer.param_groups: missing\n"
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]


def test_the_genuine_state_is_read_and_its_reader_applies_nothing(reader_inputs):
    genuine, model, state = reader_inputs
    torch_rng, numpy_rng = torch.get_rng_state(), np.random.get_state()[1].copy()
    assert read_train_state(genuine, state, model) == SAVED
    assert torch.equal(torch.get_rng_state(), torch_rng) and np.array_equal(np.random.get_state()[1], numpy_rng)


# ---- fuzz: the reader alone, on mutated copies of the genuine state ----

def paths(node, prefix=()):
    """Every position in the state; of the optimiser's per-parameter entries only the first and the last, of the
    parameter ids only the list."""
    yield prefix
    if prefix[-1:] == ("params",):
        return
    if isinstance(node, dict):
        keys = list(node)
        if prefix == ("optimizer", "state"):
            keys = keys[:1] + keys[1:][-1:]
        for k in keys:
            yield from paths(node[k], prefix + (k,))
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            yield from paths(v, prefix + (i,))


def replaced(node, path, op):
    """A copy of node with op(value) at path (op returns DELETE to drop it); containers off the path are shared."""
    if not path:
        return op(node)
    head, rest = path[0], path[1:]
    if isinstance(node, dict):
        out = dict(node)
        value = replaced(node[head], rest, op)
        if value is DELETE:
            del out[head]
        else:
            out[head] = value
        return out
    items = list(node)
    value = replaced(items[head], rest, op)
    if value is DELETE:
        del items[head]
    else:
        items[head] = value
    return type(node)(items) if isinstance(node, tuple) else items


DELETE = object()
DTYPES = [torch.float32, torch.float64, torch.float16, torch.uint8, torch.int64, torch.bool]
HUGE = [2 ** 63, 2 ** 64, 2 ** 128, -(2 ** 200), 10 ** 400]
LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.sampled_from(HUGE),
                   st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
                   st.lists(st.integers(-2, 2), max_size=3),
                   st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
                   st.builds(torch.zeros, st.lists(st.integers(0, 3), max_size=2).map(tuple),
                             dtype=st.sampled_from(DTYPES)))


def tensor_ops():
    """Mutations of a tensor: another dtype, another shape, NaN, a negative or huge value, a sparse layout."""
    def fill(x):
        def op(v):
            v = v.clone().double() if not v.is_floating_point() else v.clone()
            if v.numel():
                v.view(-1)[0] = x
            return v
        return op

    return st.sampled_from([lambda v: v.to(torch.float64), lambda v: v.to(torch.uint8), lambda v: v.reshape(-1)[:1],
                            lambda v: v.reshape(-1).repeat(2), fill(math.nan), fill(-1.0), fill(1e30),
                            lambda v: v.to_sparse() if v.dim() else v, lambda v: v.float()])


@st.composite
def mutations(draw, state):
    where = draw(st.sampled_from(list(paths(state))))
    node = state
    for key in where:
        node = node[key]
    kinds = ["replace", "insert"] + (["delete"] if where else []) + (["tensor"] * 3 if isinstance(node, torch.Tensor)
                                                                    else [])
    kind = draw(st.sampled_from(kinds))
    if kind == "replace":
        value = draw(LEAVES)
        return where, lambda _: value
    if kind == "delete":
        return where, lambda _: DELETE
    if kind == "tensor":
        return where, draw(tensor_ops())
    key = draw(st.one_of(st.text(max_size=3), st.integers(-1, 2000), st.sampled_from(["step", "state", "inc"])))
    value = draw(LEAVES)
    return where, lambda v: {**v, key: value} if isinstance(v, dict) else value


@FUZZ
@given(draws=st.data())
def test_fuzzed_training_states_are_read_or_refused_in_one_line(reader_inputs, draws):
    path, model, state = reader_inputs
    where, op = draws.draw(mutations(state))
    mutated = replaced(state, where, op)
    if isinstance(mutated, dict) and draws.draw(st.booleans()):  # a second one on top: two fields can disagree
        where, op = draws.draw(mutations(mutated))
        mutated = replaced(mutated, where, op)
    torch_rng = torch.get_rng_state()
    try:
        read_train_state(path, mutated, model)
    except InputError as e:
        message = str(e)
        assert "\n" not in message and message.isprintable(), message
        assert message.startswith(f"{path}: train") and e.field.startswith("train"), message
    assert torch.equal(torch.get_rng_state(), torch_rng)  # the reader applies nothing, not even to try a state
