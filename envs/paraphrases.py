"""Instruction paraphrases of the 18 kitchen tasks (data: envs/paraphrases.json; numpy only).

Per task: 50 ``train`` phrasings (one is sampled for every collected episode) and 10 held-out
``eval`` phrasings (never used in training). A phrase may hold one ``{slot}`` placeholder for the
templated part of the environment's instruction (the object, drawer side, burner, rack direction or
target fixture); :meth:`TaskParaphrases.instruction` reads the slot value from the environment's
templated instruction (``env.instruction(state)``) and fills it in.
"""
from __future__ import annotations

import functools
import json
import os
import re
from dataclasses import dataclass

import numpy as np

PATH = os.path.join(os.path.dirname(__file__), "paraphrases.json")
SPLITS = ("train", "eval")


def _norm(text: str) -> str:
    return re.sub(r"[^a-z0-9{} ]", "", " ".join(text.lower().replace("_", " ").split()))


@dataclass(frozen=True)
class TaskParaphrases:
    """Paraphrases of one task. ``slot`` is None for tasks without a templated part."""

    task: str
    template: str
    train: tuple[str, ...]
    eval: tuple[str, ...]
    slot: str | None = None
    slot_values: tuple[str, ...] = ()
    default_slot: str | None = None

    def extract_slot(self, env_instruction: str | None) -> str | None:
        """The slot value in the environment's templated instruction (None if the task has no slot).

        Tried in order: the template as a pattern, a known slot value inside the text (longest
        first), the default value.
        """
        if self.slot is None:
            return None
        if env_instruction:
            text = " ".join(env_instruction.replace("_", " ").split())
            pre, _, post = self.template.partition("{slot}")
            pattern = re.escape(pre.rstrip(". ")) + r"\s*(.+?)\s*" + re.escape(post.strip(". ")) + r"\W*$"
            m = re.match(pattern, text, flags=re.IGNORECASE)
            if m and m.group(1):
                return m.group(1).lower()
            low = _norm(text)
            for value in sorted(self.slot_values, key=len, reverse=True):
                if re.search(rf"\b{re.escape(value.lower())}\b", low):
                    return value
        return self.default_slot

    def fill(self, phrase: str, slot_value: str | None) -> str:
        """``phrase`` with ``{slot}`` replaced and the first letter capitalised."""
        if "{slot}" in phrase:
            if slot_value is None:
                raise ValueError(f"{self.task}: phrase {phrase!r} needs a slot value")
            phrase = phrase.replace("{slot}", slot_value)
        return phrase[:1].upper() + phrase[1:]

    def phrases(self, split: str = "train") -> tuple[str, ...]:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return self.train if split == "train" else self.eval

    def instruction(self, rng: np.random.Generator, split: str = "train",
                    env_instruction: str | None = None) -> tuple[int, str]:
        """Sample one phrasing of ``split``; returns (phrase index, filled instruction)."""
        options = self.phrases(split)
        i = int(rng.integers(len(options)))
        return i, self.fill(options[i], self.extract_slot(env_instruction))


@functools.lru_cache(maxsize=4)
def load_paraphrases(path: str = PATH) -> dict[str, TaskParaphrases]:
    """{task name: TaskParaphrases} from the json file (validated: 50 / 10 distinct phrases,
    ``{slot}`` in every phrase of a slot task and in none of the others)."""
    with open(path) as f:
        raw = json.load(f)["tasks"]
    out = {}
    for task, d in raw.items():
        tp = TaskParaphrases(task, d["template"], tuple(d["train"]), tuple(d["eval"]), d.get("slot"),
                             tuple(d.get("slot_values", ())), d.get("default_slot"))
        for split in SPLITS:
            phrases = tp.phrases(split)
            if len({_norm(p) for p in phrases}) != len(phrases):
                raise ValueError(f"{path}: task {task}: duplicate {split} phrases")
            for p in phrases:
                if (p.count("{slot}") == 1) != (tp.slot is not None) or "{" in p.replace("{slot}", ""):
                    raise ValueError(f"{path}: task {task}: bad placeholder in {p!r}")
        out[task] = tp
    return out


def sample_instruction(task: str, rng: np.random.Generator, split: str = "train",
                       env_instruction: str | None = None) -> str:
    """One paraphrase of ``task`` from ``split`` with its slot filled from ``env_instruction``."""
    table = load_paraphrases()
    if task not in table:
        raise KeyError(f"no paraphrases for task {task!r}; known: {sorted(table)}")
    return table[task].instruction(rng, split, env_instruction)[1]
