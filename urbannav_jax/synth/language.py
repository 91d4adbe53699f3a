"""Instructions naming a landmark, and the fixed text encoder that maps them to features.

Instructions are templated sentences ("walk to the red brick bookstore next to the stone
fountain", "head towards Maple Cafe, the cafe with outdoor tables across from the bank"): the
target's class (or a synonym) with one to three of its attributes, often a relation to a nearby
landmark, sometimes the instance's name. A configurable share is noisy: a wrong attribute value,
filler words, or both.

``TextEncoder`` is a pure function of the string: it finds the lexicon's phrases (longest match),
adds their latent vectors from the shared ``Concepts`` (the relation landmark's words after a
relation marker weighted lower, unknown words as small hashed nuisance vectors), normalises, and
projects to d_t through its own fixed random matrix, plus noise seeded by a hash of the string.
The visual projection is a different matrix, so the cross-modal map has to be learned.
"""

from __future__ import annotations

import functools
import hashlib
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from urbannav_jax.synth.city import (
    ATTR_WEIGHT,
    CLASSES,
    COLORS,
    DETAILS,
    MATERIALS,
    NAME_PREFIXES,
    NAME_WEIGHT,
    STYLES,
    City,
    Concepts,
)

RELATIONS = {
    "next": ("next to", "beside", "right next to"),
    "across": ("across from", "across the street from", "opposite"),
    "near": ("near", "close to", "not far from"),
}
TEMPLATES_RELATION = (
    "go to the {t} {r} the {p}",
    "walk to the {t} {r} the {p}",
    "head towards the {t} {r} the {p}",
    "find the {t} {r} the {p}",
    "make your way to the {t} {r} the {p}",
    "keep walking until you reach the {t} {r} the {p}",
    "your destination is the {t} {r} the {p}",
    "take me to the {t} {r} the {p}",
    "i want to get to the {t} {r} the {p}",
    "navigate to the {t} that is {r} the {p}",
)
TEMPLATES_PLAIN = (
    "go to the {t}",
    "walk over to the {t}",
    "head for the {t}",
    "stop at the {t}",
    "can you find the {t}",
    "the {t} is where we are going",
)
TEMPLATES_NAMED = (
    "go to {n}, the {t} {r} the {p}",
    "walk to {n}, the {t}",
    "head towards {n}, the {t} {r} the {p}",
    "meet me at {n}, the {t}",
)
FILLERS = ("um", "uh", "please", "okay", "so", "like", "just", "hmm", "you know", "basically", "i think")
RELATION_RANGE = 30.0  # metres: farthest landmark a relation may name
RELATION_SHARE = 0.7  # instructions with a relation when a partner exists
NAMED_SHARE = 0.2
REL_WEIGHT = 0.35  # weight of the relation landmark's words
NUISANCE_WEIGHT = 0.15  # weight of every other word (hashed random vector)


# ----------------------------------------------------------------------------- instructions


def describe(city: City, i: int, rng: np.random.Generator, *, max_attrs: int = 3,
             wrong: bool = False) -> str:
    """A noun phrase for landmark i: some of its attributes and its class noun (or a synonym).

    ``wrong``: one mentioned attribute takes another value of its group (a noisy instruction).
    """
    lm = city.landmarks
    c = CLASSES[lm.cls[i]]
    noun = c.synonyms[rng.integers(len(c.synonyms))] if c.synonyms and rng.random() < 0.3 else c.name
    have = {"style": int(lm.style[i]), "color": int(lm.color[i]), "material": int(lm.material[i]),
            "detail": int(lm.detail[i])}
    groups = {"style": STYLES, "color": COLORS, "material": MATERIALS, "detail": DETAILS}
    avail = [g for g, v in have.items() if v >= 0]
    k = int(rng.integers(1, min(max_attrs, len(avail)) + 1))
    said = {avail[j]: have[avail[j]] for j in sorted(rng.choice(len(avail), size=k, replace=False))}
    if wrong:
        g = list(said)[int(rng.integers(len(said)))]
        said[g] = int((said[g] + rng.integers(1, len(groups[g]))) % len(groups[g]))
    words = [groups[g][said[g]] for g in ("style", "color", "material") if g in said] + [noun]
    if "detail" in said:
        words.append(DETAILS[said["detail"]])
    return " ".join(words)


def relation_partner(city: City, i: int, rng: np.random.Generator) -> tuple[int, str] | None:
    """A landmark near i (one of the three closest, of another class if possible) and the
    relation between them: "next" (same block face), "across" (facing it across the street)
    or "near"."""
    lm = city.landmarks
    d = np.linalg.norm(lm.xz - lm.xz[i], axis=1)
    d[i] = np.inf
    cand = np.flatnonzero(d < RELATION_RANGE)
    if cand.size == 0:
        return None
    other = cand[lm.cls[cand] != lm.cls[i]]
    cand = other if other.size else cand
    cand = cand[np.argsort(d[cand], kind="stable")][:3]
    j = int(cand[rng.integers(len(cand))])
    if lm.edge[j] == lm.edge[i]:
        return j, "next"
    sep = (lm.xz[j] - lm.xz[i]) @ lm.normal[i]  # metres out of i's facade, towards its street
    if not (lm.free[i] or lm.free[j]) and lm.normal[i] @ lm.normal[j] < -0.9 and \
            abs(sep - 2 * city.facade_inset) < 3.0:
        return j, "across"
    return j, "near"


def _insert_fillers(text: str, rng: np.random.Generator) -> str:
    words = text.split(" ")
    for _ in range(int(rng.integers(1, 4))):
        words.insert(int(rng.integers(0, len(words) + 1)), FILLERS[rng.integers(len(FILLERS))])
    return " ".join(words)


def instruction(city: City, i: int, rng: np.random.Generator, *, noisy: bool) -> str:
    """One instruction naming landmark i (noisy: a wrong attribute and/or filler words)."""
    mode = rng.choice(["attribute", "filler", "both"]) if noisy else "clean"
    target = describe(city, i, rng, wrong=mode in ("attribute", "both"))
    partner = relation_partner(city, i, rng) if rng.random() < RELATION_SHARE else None
    slots = {"t": target, "n": city.landmarks.name_of(i)}
    if partner is not None:
        j, kind = partner
        slots["r"] = RELATIONS[kind][rng.integers(len(RELATIONS[kind]))]
        slots["p"] = describe(city, j, rng, max_attrs=2)
    pool = TEMPLATES_NAMED if rng.random() < NAMED_SHARE else \
        (TEMPLATES_RELATION if partner is not None else TEMPLATES_PLAIN)
    pool = [t for t in pool if partner is not None or "{r}" not in t]
    text = pool[rng.integers(len(pool))].format(**slots)
    if mode in ("filler", "both"):
        text = _insert_fillers(text, rng)
    return text[0].upper() + text[1:]


def instructions(city: City, i: int, rng: np.random.Generator, *, count: int,
                 noisy_share: float) -> list[str]:
    """``count`` distinct instructions (fewer if the draws repeat) naming landmark i."""
    out: list[str] = []
    for _ in range(count):
        text = instruction(city, i, rng, noisy=bool(rng.random() < noisy_share))
        if text not in out:
            out.append(text)
    return out


# ----------------------------------------------------------------------------- text encoder


def _seed(kind: str, text: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{kind}:{text}".encode()).digest()[:8], "little")


def _lexicon(concepts: Concepts) -> dict[tuple[str, ...], np.ndarray]:
    """Phrase (token tuple) -> its weighted latent vector."""
    lex: dict[tuple[str, ...], np.ndarray] = {}
    for c, cls in enumerate(CLASSES):
        for noun in (cls.name, *cls.synonyms):
            lex[tuple(noun.split())] = concepts.classes[c]
    for words, table in ((COLORS, concepts.colors), (MATERIALS, concepts.materials),
                         (STYLES, concepts.styles), (DETAILS, concepts.details)):
        for k, w in enumerate(words):
            lex[tuple(w.split())] = ATTR_WEIGHT * table[k]
    for k, w in enumerate(NAME_PREFIXES):
        lex[(w.lower(),)] = NAME_WEIGHT * concepts.names[k]
    return lex


MARKERS = frozenset(tuple(r.split()) for rel in RELATIONS.values() for r in rel)


@dataclass(frozen=True)
class TextEncoder:
    """The fixed text encoder: string -> (d_t,) feature. Call it on a list of strings."""

    concepts: Concepts
    matrix: np.ndarray  # (k, d_t) float32
    noise: float

    @staticmethod
    def draw(rng: np.random.Generator, concepts: Concepts, d_t: int, noise: float) -> TextEncoder:
        return TextEncoder(concepts, rng.normal(size=(concepts.dim, d_t)).astype(np.float32), noise)

    @functools.cached_property
    def _lex(self) -> tuple[dict[tuple[str, ...], np.ndarray], int]:
        lex = _lexicon(self.concepts)
        return lex, max(len(k) for k in (*lex, *MARKERS))

    @functools.cached_property
    def _nuisance_cache(self) -> dict[str, np.ndarray]:
        return {}

    def _nuisance(self, word: str) -> np.ndarray:
        """A fixed small random vector per unknown word (template words, fillers, name suffixes)."""
        v = self._nuisance_cache.get(word)
        if v is None:
            g = np.random.default_rng(_seed("word", word))
            k = self.concepts.dim
            v = self._nuisance_cache[word] = NUISANCE_WEIGHT * g.normal(size=k) / np.sqrt(k)
        return v

    def latent(self, text: str) -> np.ndarray:
        """(k,) unit latent: greedy longest-match over the lexicon; words after a relation
        marker count REL_WEIGHT; other words add their nuisance vector."""
        lex, longest = self._lex
        tokens = re.findall(r"[a-z]+", text.lower())
        z = np.zeros(self.concepts.dim)
        weight, pos = 1.0, 0
        while pos < len(tokens):
            for n in range(min(longest, len(tokens) - pos), 0, -1):
                key = tuple(tokens[pos: pos + n])
                if key in MARKERS:
                    weight = REL_WEIGHT
                    break
                if key in lex:
                    z += weight * lex[key]
                    break
            else:
                n = 1
                z += self._nuisance(tokens[pos])
            pos += n
        norm = np.linalg.norm(z)
        return z / norm if norm > 0 else z

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        """(n, d_t) float32 features of ``texts``."""
        z = np.stack([self.latent(t) for t in texts]).astype(np.float32) if len(texts) else \
            np.zeros((0, self.concepts.dim), np.float32)
        # Row by row: a batched product's rounding can depend on a row's place in the batch (BLAS
        # kernels block rows differently), and a feature must depend on its string alone.
        f = np.stack([row @ self.matrix for row in z]) if len(z) else z @ self.matrix
        if self.noise > 0:
            for i, t in enumerate(texts):
                g = np.random.default_rng(_seed("text", t))
                f[i] += self.noise * g.standard_normal(self.matrix.shape[1], dtype=np.float32)
        return f
