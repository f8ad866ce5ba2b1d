"""InputError crosses a process boundary whole: a pool's worker raises it, the parent prints its one line."""

import pickle

from runtime.core.errors import InputError


def test_input_error_pickles_by_its_parts():
    e = InputError("/data/a.json", "frames[2].images.CAM_FRONT", "image data is corrupt")
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is InputError
    assert (back.file, back.field, back.problem) == (e.file, e.field, e.problem)
    assert str(back) == "/data/a.json: frames[2].images.CAM_FRONT: image data is corrupt"
