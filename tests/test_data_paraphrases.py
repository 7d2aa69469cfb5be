"""Instruction paraphrases: all 18 tasks, 50 train + 10 held-out each, disjoint, slots filled."""
import re

import numpy as np
import pytest

from envs.paraphrases import load_paraphrases, sample_instruction

# The 18 RoboCasa atomic target tasks (shared/reference/kitchen_tasks.md section 1).
TASKS = {"PickPlaceCounterToCabinet", "PickPlaceCounterToStove", "PickPlaceDrawerToCounter",
         "PickPlaceSinkToCounter", "PickPlaceToasterToCounter", "OpenCabinet", "CloseFridge",
         "CloseToasterOvenDoor", "OpenDrawer", "SlideDishwasherRack", "TurnOffStove",
         "TurnOnSinkFaucet", "TurnOnElectricKettle", "TurnOnMicrowave", "CoffeeSetupMug",
         "CloseBlenderLid", "OpenStandMixerHead", "NavigateKitchen"}


def _norm(s):
    return re.sub(r"[^a-z0-9{} ]", "", " ".join(s.lower().split()))


def test_every_task_has_50_train_and_10_eval_paraphrases():
    table = load_paraphrases()
    assert set(table) == TASKS
    for task, tp in table.items():
        assert len(tp.train) == 50 and len(tp.eval) == 10, task
        assert len({_norm(p) for p in tp.train}) == 50, task
        assert len({_norm(p) for p in tp.eval}) == 10, task


def test_no_held_out_phrase_appears_in_training():
    table = load_paraphrases()
    all_train = {_norm(p) for tp in table.values() for p in tp.train}
    for task, tp in table.items():
        for p in tp.eval:
            assert _norm(p) not in all_train, (task, p)


def test_phrasings_are_varied():
    for task, tp in load_paraphrases().items():
        first_words = {p.split()[0].lower() for p in tp.train}
        assert len(first_words) >= 8, (task, first_words)


@pytest.mark.parametrize("task,env_text,value", [
    ("OpenDrawer", "Open the drawer under the coffee machine.", "coffee machine"),
    ("TurnOffStove", "Turn off the front_left burner of the stove.", "front left"),
    ("NavigateKitchen", "navigate to the coffee machine", "coffee machine"),
    ("PickPlaceCounterToCabinet", "Pick the apple from the counter and place it in the cabinet.",
     "apple"),
    ("SlideDishwasherRack", "Slide the dishwasher rack in.", "in"),
])
def test_slots_are_read_from_the_env_instruction(task, env_text, value):
    tp = load_paraphrases()[task]
    assert tp.slot is not None and tp.extract_slot(env_text) == value
    rng = np.random.default_rng(0)
    for split in ("train", "eval"):
        for _ in range(20):
            text = sample_instruction(task, rng, split, env_text)
            assert "{" not in text and value in text.lower()


def test_slotless_tasks_and_sampling_splits():
    rng = np.random.default_rng(1)
    tp = load_paraphrases()["CloseFridge"]
    assert tp.slot is None and tp.extract_slot("Close the fridge doors.") is None
    train = {sample_instruction("CloseFridge", rng, "train") for _ in range(300)}
    assert train <= set(tp.train) and len(train) > 40
    assert {sample_instruction("CloseFridge", rng, "eval") for _ in range(100)} <= set(tp.eval)
    with pytest.raises(KeyError, match="no paraphrases"):
        sample_instruction("FlyToTheMoon", rng)
    with pytest.raises(ValueError, match="split"):
        tp.phrases("test")
