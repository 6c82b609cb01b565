"""The seeded draw of test questions that every system of a large benchmark is scored on."""

from __future__ import annotations

import pytest

from bev_connector.eval.metrics import EvalRecord
from bev_connector.eval.test_questions import draw_test_questions, keep_questions

IDS = [f"q{i}" for i in range(30)]
TASKS_OF = ["los"] * 12 + ["availability"] * 10 + ["blockage"] * 8


def test_the_named_tasks_are_drawn_down_and_the_others_kept_whole():
    kept = draw_test_questions(IDS, TASKS_OF, {"los": 5, "availability": 4})
    task = dict(zip(IDS, TASKS_OF, strict=True))
    assert [task[i] for i in kept].count("los") == 5
    assert [task[i] for i in kept].count("availability") == 4
    assert [i for i in kept if task[i] == "blockage"] == IDS[22:]
    assert kept == [i for i in IDS if i in set(kept)]  # the split's order
    # a task with fewer questions than asked keeps them all
    assert len(draw_test_questions(IDS, TASKS_OF, {"blockage": 100})) == 30


def test_the_draw_depends_on_its_seed_only_not_on_the_mappings_order():
    one = draw_test_questions(IDS, TASKS_OF, {"los": 5, "availability": 4})
    two = draw_test_questions(IDS, TASKS_OF, {"availability": 4, "los": 5})
    assert one == two
    others = {tuple(draw_test_questions(IDS, TASKS_OF, {"los": 5}, seed=s)) for s in range(6)}
    assert len(others) > 1


def test_bad_draws_are_refused_naming_the_problem():
    with pytest.raises(ValueError, match="per_task"):
        draw_test_questions(IDS, TASKS_OF, {"weather": 3})
    with pytest.raises(ValueError, match="per_task"):
        draw_test_questions(IDS, TASKS_OF, {"los": 0})
    with pytest.raises(ValueError, match="same length"):
        draw_test_questions(IDS, TASKS_OF[:-1], {"los": 1})


def test_records_outside_the_draw_are_dropped():
    records = [EvalRecord(i, 0, "los", "noon", 1, 1) for i in IDS[:4]]
    assert [r.sample_id for r in keep_questions(records, {"q1", "q3"})] == ["q1", "q3"]
    assert keep_questions(records, None) == records
