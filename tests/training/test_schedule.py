"""The query schedule in a real training run: it stops asking, keeps that on resume and asks again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _find_resumed
from tests.conftest import make_trainer

pytestmark = pytest.mark.e2e


STOPPING = ["preference.queries.rule='disagreement'", "preference.queries.candidates=3",
            "preference.queries.stop_after_stable=1", "preference.queries.stable_accuracy=1.0",
            "preference.queries.stable_disagreement=0.5"]


def test_a_run_stops_asking_keeps_that_on_resume_and_asks_again_when_told(tmp_path: Path) -> None:
    trainer = make_trainer(tmp_path, *STOPPING)
    messages: list[str] = []
    trainer.log = messages.append
    trainer.schedule.log = messages.append
    trainer.train()
    # initial fit; round 1 sets the accuracy to compare with; round 2 is stable -> no more questions
    assert trainer.totals.refits == 1 + 2 and not trainer.schedule.queries.asking
    assert any("no more questions" in m for m in messages)
    ids = trainer.dataset.pair_id
    assert ids.max() == 24 + 2 * 4 - 1 and len(np.unique(ids)) == len(ids)  # consecutive ids, none reused
    assert trainer.pref_listener.model.committee.num_members == 3
    run = trainer.run

    run_again, spec = _find_resumed(None, str(run.path), ["train.iterations=10"])
    resumed = Trainer(spec, run_again, log=lambda _m: None)
    resumed.train(resume_from=run.latest_checkpoint())
    assert resumed.totals.refits == 3 and not resumed.schedule.queries.asking  # still stable, still silent

    run_third, spec = _find_resumed(None, str(run.path), ["train.iterations=14",
                                                          "preference.queries.stable_disagreement=0.0"])
    third = Trainer(spec, run_third, log=lambda _m: None)
    said: list[str] = []
    third.schedule.log = said.append
    third.train(resume_from=run.latest_checkpoint())
    assert any("disagrees again" in m for m in said)
    assert third.totals.refits > 3  # asked and refitted again
