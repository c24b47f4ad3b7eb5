"""Split expressions: ``SPLIT/val``, ``SPLIT/fit`` and ``A+B`` (curate.sim.env.select_objects)."""

from __future__ import annotations

import pytest

from curate.errors import CurateError
from curate.sim.env import in_holdout, select_objects


def _manifest(n: int = 200) -> dict:
    objs = [{"id": f"d/o{i:03d}", "split": "train" if i < 150 else "unseen:d", "tags": []} for i in range(n)]
    return {"objects": objs}


def test_holdout_is_a_fixed_tenth_that_depends_on_the_id_alone():
    m = _manifest()
    val = {o["id"] for o in select_objects(m, "train/val", "m")}
    fit = {o["id"] for o in select_objects(m, "train/fit", "m")}
    assert not val & fit and len(val | fit) == 150
    assert 5 <= len(val) <= 30  # a tenth, give or take the hash
    # Removing other objects does not move an object between the slices.
    fewer = {"objects": [o for o in m["objects"] if o["id"] not in sorted(fit)[:50]]}
    assert {o["id"] for o in select_objects(fewer, "train/val", "m")} == val
    assert all(in_holdout(i) for i in val) and not any(in_holdout(i) for i in fit)


def test_union_keeps_each_object_once_in_id_order():
    m = _manifest()
    both = select_objects(m, "unseen:d+train/val+unseen:d", "m")
    ids = [o["id"] for o in both]
    assert ids == sorted(set(ids))
    assert len(ids) == 50 + len(select_objects(m, "train/val", "m"))


def test_an_empty_part_is_an_error_naming_it():
    with pytest.raises(CurateError, match="'test'"):
        select_objects(_manifest(), "train/val+test", "m")
    with pytest.raises(CurateError, match="no objects in split 'nosuch/val'|'nosuch'"):
        select_objects(_manifest(), "nosuch/val", "m")
