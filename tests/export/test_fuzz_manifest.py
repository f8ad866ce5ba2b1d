"""Property: whatever is done to a valid manifest.json (types, numbers, nesting, keys, unicode, bytes), reading
the artifacts either succeeds or raises InputError in one printable line naming the file and a field. The same
mutations as tests/runtime/test_fuzz_inputs.py, on a real export."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
from artifact_builders import shared_tiny
from hypothesis import given
from hypothesis import strategies as st

from runtime.artifacts.manifest import read_manifest
from runtime.core.errors import InputError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "runtime"))
import test_fuzz_inputs as fuzz  # noqa: E402 - the shared mutations; a module object, so no test is collected twice

MANIFEST_EXAMPLES = int(os.environ.get("STARTRACK_FUZZ_EXAMPLES", "80"))


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    _, shipped, _ = shared_tiny(tmp_path_factory)
    work = tmp_path_factory.mktemp("fuzz-manifest") / "art"
    shutil.copytree(shipped, work)
    original = json.loads((work / "manifest.json").read_text())
    read_manifest(work)  # the unmutated export is valid
    return work, original


@fuzz.FUZZ.__class__(fuzz.FUZZ, max_examples=MANIFEST_EXAMPLES)
@given(data=st.data())
def test_fuzzed_manifests_are_read_or_refused_in_one_line(artifacts, data):
    work, original = artifacts
    (work / "manifest.json").write_bytes(fuzz.mutated_bytes(data, original))
    try:
        read_manifest(work)
    except InputError as e:
        fuzz.check_one_line(e, {str(work / "manifest.json"), str(work)}, under=work)
