"""Outfits: which garment families a subject wears, drawn with configured proportions.

A subject gets one top, one bottom, hair, shoes and sometimes a hat. A dress takes the place of
both top and bottom (tight shorts under it, as under a skirt); a long coat goes over the bottom
(a skirt under a coat is drawn as shorts: the coat's shell would hide it). Families are named by
their garment labels (``garments.LABELS``), the proportions are ``OutfitConfig`` fields.

Draw order matters for reproducibility: families that existed before are drawn with the same
random numbers as before, so with the old proportions (``LEGACY_PROPORTIONS``) a seed gives the
old outfits; new draws come after them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gdna_cli.data.garments import (
    LABEL,
    MM,
    SIDES,
    BodyFrame,
    Bottom,
    HairCap,
    HatDome,
    LongHair,
    Query,
    Shoes,
    ShoeVolume,
    Top,
)
from gdna_cli.data.headwear import Brim, Hood, Ponytail
from gdna_cli.data.shells import Tube
from gdna_cli.errors import GdnaError

TOPS = ("tight-top", "t-shirt", "jacket", "hoodie", "tank-top", "dress", "long-coat")
BOTTOMS = ("shorts", "trousers", "skirt", "wide-trousers")
HAIR = ("hair-long", "hair-short", "hair-ponytail")
HATS = ("cap", "beanie")
DRESS_LENGTHS = ("mini", "knee", "midi")

Table = tuple[tuple[str, float], ...]


@dataclasses.dataclass(frozen=True)
class OutfitConfig:
    """Garment families and their proportions (relative weights; each table is normalised).

    Defaults (our choice, for a varied mix): bare arms (t-shirt, tank top, dress) in about half of
    the subjects, bare legs (shorts, skirts, mini and knee dresses) in about half, a skirt or dress
    in about 40% and a bulky top (jacket, hoodie, long coat) in about a third.
    """

    tops: Table = (("tight-top", 0.13), ("t-shirt", 0.2), ("jacket", 0.11), ("hoodie", 0.12), ("tank-top", 0.14),
                   ("dress", 0.2), ("long-coat", 0.1))
    bottoms: Table = (("shorts", 0.28), ("trousers", 0.28), ("skirt", 0.28), ("wide-trousers", 0.16))
    hair: Table = (("hair-long", 0.35), ("hair-short", 0.4), ("hair-ponytail", 0.25))
    dress_lengths: Table = (("mini", 0.35), ("knee", 0.35), ("midi", 0.3))
    hat_prob: float = 0.15
    hats: Table = (("cap", 0.6), ("beanie", 0.4))
    # Below the knee a loose shell moves this share of a leg's weight from the thigh to the shin:
    # a midi hem then swings partly with the shins instead of sticking out along the thighs.
    loose_knee_share: float = 0.3
    # Skirts, dresses and long coats filled between the wall and the legs (shells.Tube.solid), as scans of real
    # people come out where no camera sees under the hem; False: 1-2 cm cloth walls with air inside (the default
    # before 2026-12-25; models trained on those tear the skirts, docs/runs/solid-skirts).
    solid_loose: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise GdnaError naming the first bad field."""
        for name, known in (("tops", TOPS), ("bottoms", BOTTOMS), ("hair", HAIR), ("dress_lengths", DRESS_LENGTHS),
                            ("hats", HATS)):
            table = getattr(self, name)
            try:
                names = [str(n) for n, _ in table]
                probs = [float(p) for _, p in table]
            except (TypeError, ValueError):
                raise GdnaError(f"outfit.{name}: must be (family, proportion) pairs") from None
            if not names:
                raise GdnaError(f"outfit.{name}: needs at least one family")
            unknown = [n for n in names if n not in known]
            if unknown:
                raise GdnaError(f"outfit.{name}: unknown family {unknown[0]!r} (known: {', '.join(known)})")
            if len(set(names)) != len(names):
                raise GdnaError(f"outfit.{name}: a family is listed twice")
            if not all(math.isfinite(p) and p >= 0 for p in probs) or sum(probs) <= 0:
                raise GdnaError(f"outfit.{name}: proportions must be finite, >= 0 and not all 0")
        for name in ("hat_prob", "loose_knee_share"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= float(value) <= 1.0):
                raise GdnaError(f"outfit.{name}: must be a number in [0, 1], got {value!r}")

    def proportions(self, name: str) -> dict[str, float]:
        """A table as normalised probabilities: family -> p."""
        table = getattr(self, name)
        total = sum(p for _, p in table)
        return {n: p / total for n, p in table}


# The proportions before the new families (gdna-synth-1): with these a seed draws the same
# outfits as it did then (skirts excepted: they are now rest-pose shells).
LEGACY_PROPORTIONS = OutfitConfig(
    tops=(("tight-top", 0.35), ("t-shirt", 0.4), ("jacket", 0.25)),
    bottoms=(("shorts", 0.3), ("trousers", 0.58), ("skirt", 0.12)),
    hair=(("hair-long", 0.4), ("hair-short", 0.6)),
    hat_prob=0.0,
    solid_loose=False,  # generator 1's skirts were cloth walls
)


def pick(rng: np.random.Generator, table: Table) -> str:
    """One family name from a (name, proportion) table; one uniform draw."""
    names = [n for n, _ in table]
    probs = np.array([p for _, p in table], np.float64)
    return names[rng.choice(len(names), p=probs / probs.sum())]


def inner_rest_points(frame: BodyFrame, offsets: list) -> np.ndarray:
    """The rest-pose surface (M, 3) of the trunk and legs with the offset garments on."""
    vertex = np.flatnonzero(frame.trunk_mask())
    q = Query.at_vertices(frame, vertex)
    o = np.max(np.stack([g.offset(frame, q) for g in offsets], 1), axis=1)
    points = frame.vertices[vertex] + frame.normals[vertex] * o[:, None]
    return frame.rest_points(points, vertex)


@dataclasses.dataclass
class Outfit:
    """A top, a bottom, hair, shoes and maybe a hat for one subject."""

    offsets: list  # garments with .offset(frame, q) and .label
    volumes: list  # free volumes with .signed_distance(x), .label, .loose and maybe .skin(x, carried, bones)

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, config: OutfitConfig | None = None) -> Outfit:
        config = config or OutfitConfig()
        top = pick(rng, config.tops)
        bottom = pick(rng, config.bottoms)
        hair = pick(rng, config.hair)
        if top == "long-coat" and bottom == "skirt":
            bottom = "shorts"
        offsets = [Top.draw(rng, frame, top)]
        tubes = []

        def shell(label: str, **kwargs) -> Tube:
            return Tube.draw(rng, frame, label, knee_share=config.loose_knee_share, solid=config.solid_loose, **kwargs)

        if top == "dress":
            offsets.append(Bottom.draw(rng, frame, "shorts", under=True))
            tubes.append(shell("dress", length=pick(rng, config.dress_lengths)))
        elif bottom == "skirt":
            offsets.append(Bottom.draw(rng, frame, "shorts", under=True))  # under the skirt, as in reality
            tubes.append(shell("skirt"))
        else:
            offsets.append(Bottom.draw(rng, frame, bottom))
        if top == "long-coat":
            tubes.append(shell("long-coat"))
        volumes: list = list(tubes)
        offsets.append(Shoes.draw(rng, frame))
        volumes.extend(ShoeVolume.draw(rng, frame, side) for side in SIDES)
        cap = HairCap.draw(rng, frame, long=hair == "hair-long", tied=hair == "hair-ponytail")
        offsets.append(cap)
        if hair == "hair-long":
            volumes.append(LongHair.draw(rng, frame))
        elif hair == "hair-ponytail":
            volumes.append(Ponytail.draw(rng, frame))
        if top == "hoodie":
            volumes.append(Hood.draw(rng, frame))
        if rng.random() < config.hat_prob:
            dome = HatDome.draw(rng, frame, cap, pick(rng, config.hats))
            offsets.append(dome)
            if dome.style == "cap":
                volumes.append(Brim.draw(rng, frame, dome))
        # Shells are fitted last, around the body and the garments under them: a skirt goes under
        # the top (the top's hem then lies over it), a dress or coat over everything (its own upper
        # part included), an outer shell around an inner one.
        shells = []
        for tube in tubes:
            under = offsets[1:] if tube.label == "skirt" else offsets
            inner = np.concatenate([inner_rest_points(frame, under)] + shells)
            shells.append(tube.fit(inner).surface_samples())
        return Outfit(offsets, volumes)

    @property
    def description(self) -> list[str]:
        return list(dict.fromkeys([g.label for g in self.offsets] + [v.label for v in self.volumes]))

    def offset(self, frame: BodyFrame, q: Query) -> tuple[np.ndarray, np.ndarray]:
        """The combined offset (N,) (the max over garments: outer layers win) and the label of the winner."""
        per = np.stack([g.offset(frame, q) for g in self.offsets], 1)
        winner = per.argmax(1)
        o = per[np.arange(len(per)), winner]
        labels = np.array([LABEL[g.label] for g in self.offsets])[winner]
        labels = np.where(o > 0.5 * MM, labels, LABEL["skin"])
        return o, labels
