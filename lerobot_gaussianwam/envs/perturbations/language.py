"""language: paraphrased instructions (``language_paraphrases.json``)."""

from __future__ import annotations

import json
from functools import cached_property
from importlib import resources

import numpy as np

from .protocol import LiberoPerturbation


class LanguagePerturbation(LiberoPerturbation):
    """Paraphrases the instruction; each level adds one kind of rewrite (synonyms, a
    polite frame, object re-description, a distracting clause, a verbose rewrite)."""

    name = "language"

    @cached_property
    def table(self) -> dict:
        return json.loads(resources.files(__package__).joinpath("language_paraphrases.json").read_text())

    @property
    def task_description(self) -> str:
        return self.paraphrase(self.libero.task_description)

    def paraphrase(self, text: str) -> str:
        if self.level == 0:
            return text
        rng = np.random.default_rng([self.seed, self.episode, 7])
        table = self.table
        words = text.split()
        out = []
        i = 0
        while i < len(words):  # level >= 1: verb phrases and function words by synonyms
            two = " ".join(words[i : i + 2])
            if two in table["phrases"]:
                out.append(rng.choice(table["phrases"][two]))
                i += 2
                continue
            word = words[i]
            if word in table["words"] and (self.level >= 2 or word in table["verbs"]):
                out.append(rng.choice(table["words"][word]))
            else:
                out.append(word)
            i += 1
        sentence = " ".join(out)
        if self.level >= 3:
            for noun, alternatives in table["objects"].items():
                if noun in sentence:
                    sentence = sentence.replace(noun, str(rng.choice(alternatives)))
        if self.level >= 2:
            sentence = str(rng.choice(table["frames"])).format(sentence)
        if self.level >= 4:
            sentence = f"{sentence} {rng.choice(table['distractors'])}"
        if self.level >= 5:
            sentence = str(rng.choice(table["verbose"])).format(sentence)
        return sentence
