"""The shipped bundle gives the same tokens as when ``data/shipped_answers.json`` was written (see stored_answers)."""

import json

from model.forecaster import Forecaster
from tests.model.stored_answers import ANSWERS, answer_hashes, stored_requests


def test_the_shipped_bundle_answers_every_stored_request_as_before():
    stored = json.loads(ANSWERS.read_text())["hashes"]
    assert len(stored) == len(stored_requests()) == 50
    got = answer_hashes(Forecaster.load())
    changed = [i for i, (a, b) in enumerate(zip(got, stored)) if a != b]
    assert not changed, f"requests {changed} now get other tokens than the stored ones"
