"""Procedural cities: a street grid with sidewalks, named landmarks with attributes, pedestrians.

Map frame: the ground plane ``(x, z)`` in metres, with the camera convention of the walks
(DPVO/OpenCV, y points down): a yaw ``psi`` faces ``(sin psi, cos psi)`` and has its right-hand
side at ``(cos psi, -sin psi)``.

A city is ``nb x nb`` rectangular blocks separated by streets. Every block is ringed by a
sidewalk; the walkable network is the sidewalk graph: four corner nodes per block, one edge per
block face (walking along the sidewalk) and crosswalk edges between the facing corners of two
neighbouring blocks (crossing a street at an intersection). Landmarks stand on the block faces:
facade landmarks (shops, banks, churches...) can only be seen from the street they face;
free-standing ones (fountains, statues, kiosks...) sit on the sidewalk and are seen from all sides.

The landmark taxonomy is the shared vocabulary of both modalities: ``Concepts`` gives every class
and attribute a fixed latent vector, which ``render`` draws into the visual features and
``language`` reads back out of instruction words.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ----------------------------------------------------------------------------- taxonomy

COLORS = ("red", "green", "blue", "yellow", "white", "black", "grey", "brown", "orange", "purple")
MATERIALS = ("brick", "glass", "stone", "wooden", "metal", "marble", "concrete", "bronze")
STYLES = ("tall", "small", "large", "old", "modern", "narrow", "wide", "ornate")
DETAILS = (
    "with a striped awning", "with a large clock", "with neon signs", "with arched windows",
    "with outdoor tables", "with a domed roof", "with a pointed spire", "with hanging plants",
    "with a flag on top", "with a round window", "with a revolving door", "with a mosaic",
)
# First words of instance names ("Harbor Books"); none collides with an attribute word.
NAME_PREFIXES = (
    "Harbor", "Maple", "Sunrise", "Union", "Liberty", "Riverside", "Central", "Crown", "Victoria",
    "Lincoln", "Parkview", "Station", "Hillside", "Pioneer", "Summit", "Lakeside", "Elm", "Willow",
    "Cedar", "Heritage", "Northgate", "Kingsway", "Meridian", "Orchard", "Alder", "Beacon",
    "Regent", "Highland", "Bridgeport", "Juniper",
)


@dataclass(frozen=True)
class LandmarkClass:
    name: str  # canonical noun phrase of instructions
    synonyms: tuple[str, ...]  # paraphrases, mapped to the same concept
    free: bool  # free-standing (seen from all sides) rather than part of a facade
    materials: tuple[str, ...]
    details: tuple[str, ...]  # detail phrases (from DETAILS) this class may show
    size: tuple[float, float]  # width, height in metres (the box projected for label bboxes)
    suffix: str  # second word of instance names


def _cls(name, synonyms, materials, details, size, suffix, free=False) -> LandmarkClass:
    return LandmarkClass(name, tuple(synonyms), free, tuple(materials), tuple(details), size, suffix)


_AWN, _CLK, _NEON, _ARCH, _TAB, _DOME, _SPIRE, _PLANT, _FLAG, _ROUND, _DOOR, _MOSAIC = DETAILS

CLASSES: tuple[LandmarkClass, ...] = (
    _cls("bookstore", ["book shop"], ["brick", "wooden", "stone", "glass"], [_AWN, _ARCH, _ROUND, _PLANT], (8, 5), "Books"),
    _cls("cafe", ["coffee shop"], ["brick", "wooden", "glass"], [_AWN, _TAB, _PLANT, _NEON], (7, 4), "Cafe"),
    _cls("bank", [], ["stone", "marble", "glass", "concrete"], [_CLK, _ARCH, _DOOR, _FLAG], (14, 10), "Bank"),
    _cls("bakery", [], ["brick", "wooden", "stone"], [_AWN, _TAB, _ROUND], (7, 4), "Bakery"),
    _cls("pharmacy", ["drugstore"], ["glass", "brick", "concrete"], [_NEON, _AWN, _DOOR], (8, 4), "Pharmacy"),
    _cls("restaurant", ["eatery"], ["brick", "wooden", "glass", "stone"], [_AWN, _TAB, _NEON, _PLANT], (10, 5), "Kitchen"),
    _cls("hotel", [], ["brick", "glass", "stone", "concrete"], [_DOOR, _FLAG, _ARCH, _NEON], (20, 25), "Hotel"),
    _cls("supermarket", ["grocery store"], ["concrete", "glass", "brick"], [_NEON, _AWN, _DOOR], (25, 6), "Market"),
    _cls("cinema", ["movie theater"], ["concrete", "glass", "brick"], [_NEON, _ROUND, _MOSAIC], (18, 9), "Cinema"),
    _cls("museum", [], ["stone", "marble", "glass"], [_DOME, _ARCH, _FLAG, _MOSAIC], (30, 14), "Museum"),
    _cls("church", [], ["stone", "brick"], [_SPIRE, _ROUND, _CLK, _ARCH], (16, 22), "Church"),
    _cls("library", [], ["stone", "brick", "glass"], [_ARCH, _CLK, _DOME], (20, 12), "Library"),
    _cls("post office", [], ["brick", "stone", "concrete"], [_FLAG, _CLK, _ARCH], (14, 8), "Post"),
    _cls("flower shop", ["florist"], ["wooden", "glass", "brick"], [_AWN, _PLANT, _TAB], (6, 4), "Flowers"),
    _cls("pub", ["bar"], ["brick", "wooden", "stone"], [_PLANT, _NEON, _ROUND], (8, 5), "Tavern"),
    _cls("clothing store", ["boutique"], ["glass", "brick", "concrete"], [_AWN, _NEON, _DOOR], (9, 5), "Outfitters"),
    _cls("hardware store", [], ["brick", "concrete", "metal"], [_AWN, _NEON, _FLAG], (12, 5), "Hardware"),
    _cls("office tower", ["office building"], ["glass", "concrete", "metal", "stone"], [_DOOR, _FLAG, _CLK], (24, 60), "Tower"),
    _cls("apartment building", ["apartment block"], ["brick", "concrete", "stone"], [_PLANT, _ARCH, _ROUND], (20, 18), "Apartments"),
    _cls("theater", ["playhouse"], ["stone", "brick", "marble"], [_NEON, _ARCH, _DOME, _MOSAIC], (20, 14), "Theater"),
    _cls("barber shop", ["hair salon"], ["brick", "glass", "wooden"], [_AWN, _NEON], (5, 4), "Barbers"),
    _cls("ice cream shop", ["ice cream parlor"], ["wooden", "glass", "brick"], [_AWN, _TAB, _NEON], (6, 4), "Creamery"),
    _cls("gym", ["fitness center"], ["glass", "concrete", "metal"], [_NEON, _DOOR, _FLAG], (15, 6), "Fitness"),
    _cls("school", [], ["brick", "stone", "concrete"], [_FLAG, _CLK, _ARCH], (30, 10), "School"),
    _cls("mural", ["wall painting"], ["brick", "concrete"], [_MOSAIC], (10, 6), "Mural"),
    _cls("fountain", [], ["stone", "marble", "bronze", "metal"], [], (4, 2.5), "Fountain", free=True),
    _cls("statue", [], ["bronze", "stone", "marble"], [], (2, 4), "Statue", free=True),
    _cls("clock tower", [], ["stone", "brick", "metal"], [_FLAG], (5, 20), "Clock", free=True),
    _cls("bus stop", ["bus shelter"], ["glass", "metal"], [], (4, 2.7), "Stop", free=True),
    _cls("newsstand", ["news kiosk"], ["wooden", "metal", "glass"], [_AWN, _FLAG], (3, 2.5), "News", free=True),
    _cls("phone booth", [], ["metal", "glass"], [], (1.2, 2.4), "Booth", free=True),
    _cls("monument", ["memorial"], ["stone", "marble", "bronze"], [_FLAG], (4, 8), "Memorial", free=True),
    _cls("sculpture", [], ["metal", "bronze", "stone", "glass"], [], (3, 4), "Sculpture", free=True),
)
FREE_SHARE = 0.25  # share of free-standing landmarks among all landmarks

# Weights of a landmark's parts in its latent vector; language.py weighs the words the same way.
ATTR_WEIGHT = 0.6
NAME_WEIGHT = 0.4


@dataclass(frozen=True)
class Concepts:
    """Fixed latent vectors (rows of dim k) of every class and attribute value: the meaning both
    modalities encode. Drawn once from the benchmark seed, shared by all cities and splits."""

    classes: np.ndarray  # (len(CLASSES), k)
    colors: np.ndarray  # (len(COLORS), k)
    materials: np.ndarray  # (len(MATERIALS), k)
    styles: np.ndarray  # (len(STYLES), k)
    details: np.ndarray  # (len(DETAILS), k)
    names: np.ndarray  # (len(NAME_PREFIXES), k)

    @property
    def dim(self) -> int:
        return int(self.classes.shape[1])

    @staticmethod
    def draw(rng: np.random.Generator, dim: int) -> Concepts:
        def table(n: int) -> np.ndarray:  # unit-norm rows, nearly orthogonal for dim >> 1
            v = rng.normal(size=(n, dim))
            return v / np.linalg.norm(v, axis=1, keepdims=True)

        return Concepts(table(len(CLASSES)), table(len(COLORS)), table(len(MATERIALS)),
                        table(len(STYLES)), table(len(DETAILS)), table(len(NAME_PREFIXES)))

    def landmark_latent(self, lm: Landmarks) -> np.ndarray:
        """(L, k): class + weighted attributes (absent style/detail add nothing) + weighted name."""
        z = self.classes[lm.cls] + ATTR_WEIGHT * (self.colors[lm.color] + self.materials[lm.material])
        z = z + ATTR_WEIGHT * np.where((lm.style >= 0)[:, None], self.styles[np.maximum(lm.style, 0)], 0.0)
        z = z + ATTR_WEIGHT * np.where((lm.detail >= 0)[:, None], self.details[np.maximum(lm.detail, 0)], 0.0)
        return z + NAME_WEIGHT * self.names[lm.name]


# ----------------------------------------------------------------------------- city structures


@dataclass(frozen=True)
class Landmarks:
    """Struct of arrays, L landmarks. Indices point into the taxonomy tuples above."""

    xz: np.ndarray  # (L, 2) ground position of the landmark's centre on its facade line
    normal: np.ndarray  # (L, 2) unit outward normal of the facade (towards its street)
    free: np.ndarray  # (L,) bool, free-standing: visible from every side
    cls: np.ndarray  # (L,) int, CLASSES index
    color: np.ndarray  # (L,) int, COLORS index
    material: np.ndarray  # (L,) int, MATERIALS index
    style: np.ndarray  # (L,) int, STYLES index or -1
    detail: np.ndarray  # (L,) int, DETAILS index or -1
    name: np.ndarray  # (L,) int, NAME_PREFIXES index
    size: np.ndarray  # (L, 2) width, height in metres
    edge: np.ndarray  # (L,) int, the sidewalk edge (block face) it stands on
    along: np.ndarray  # (L,) metres along that edge from its first node

    def __len__(self) -> int:
        return int(self.cls.shape[0])

    def name_of(self, i: int) -> str:
        return f"{NAME_PREFIXES[self.name[i]]} {CLASSES[self.cls[i]].suffix}"


@dataclass(frozen=True)
class Pedestrians:
    """Q pedestrians, each circling one block's sidewalk loop at constant speed."""

    rect: np.ndarray  # (Q, 4) x0 z0 x1 z1 of the loop
    speed: np.ndarray  # (Q,) signed m/s along the loop (sign = direction)
    phase: np.ndarray  # (Q,) metres along the loop at clock time 0

    def positions(self, clock_F: np.ndarray) -> np.ndarray:
        """(F, Q, 2) positions at the given clock times (seconds)."""
        x0, z0, x1, z1 = (self.rect[:, i] for i in range(4))
        w, d = x1 - x0, z1 - z0
        u = np.mod(self.phase + self.speed * np.asarray(clock_F)[:, None], 2 * (w + d))  # (F, Q)
        # Walk the rectangle's four sides counter-clockwise from (x0, z0).
        s1, s2, s3 = w, w + d, 2 * w + d
        x = np.select([u < s1, u < s2, u < s3], [x0 + u, x1, x1 - (u - s2)], x0)
        z = np.select([u < s1, u < s2, u < s3], [z0, z0 + (u - s1), z1], z1 - (u - s3))
        return np.stack([x, z], axis=-1)


@dataclass(frozen=True)
class City:
    """One city: street grid, sidewalk graph with all-pairs routes, landmarks, pedestrians."""

    name: str
    xs: np.ndarray  # (nb+1,) x of the north-south street centre lines, increasing
    zs: np.ndarray  # (nb+1,) z of the east-west street centre lines, increasing
    road_half: float  # half the carriageway width, metres
    sidewalk: float  # sidewalk width, metres
    nodes: np.ndarray  # (N, 2) sidewalk corner nodes, N = 4 per block
    edges: np.ndarray  # (E, 2) int node pairs; block faces first (4 per block), then crosswalks
    edge_len: np.ndarray  # (E,) metres
    route_cost: np.ndarray  # (N, N) cheapest route cost between nodes (crossings cost extra)
    next_hop: np.ndarray  # (N, N) int, first node after i on the cheapest route i -> j
    landmarks: Landmarks
    pedestrians: Pedestrians
    block_style: np.ndarray  # (nb*nb, ks) facade appearance of each block (a nuisance signal)

    @property
    def blocks(self) -> int:
        return int(self.xs.shape[0] - 1)

    @property
    def walk_inset(self) -> float:
        """Distance from a street centre line to the middle of its sidewalks."""
        return self.road_half + self.sidewalk / 2

    @property
    def facade_inset(self) -> float:
        """Distance from a street centre line to the facades along it."""
        return self.road_half + self.sidewalk

    @property
    def num_faces(self) -> int:
        return 4 * self.blocks * self.blocks

    def neighbours(self, node: int) -> np.ndarray:
        """(n, 2) rows [neighbour node, edge id] of a node."""
        return self._adjacency[node]

    def edge_between(self, a: int, b: int) -> int:
        return self._edge_index[(a, b)]

    def route(self, a: int, b: int) -> list[int]:
        """Nodes of the cheapest route a -> b, both ends included."""
        out = [a]
        while out[-1] != b:
            out.append(int(self.next_hop[out[-1], b]))
        return out

    def __repr__(self) -> str:
        return (f"City({self.name!r}, blocks={self.blocks}, landmarks={len(self.landmarks)}, "
                f"pedestrians={len(self.pedestrians.speed)})")

    def __post_init__(self):
        adj: list[list[tuple[int, int]]] = [[] for _ in range(len(self.nodes))]
        index: dict[tuple[int, int], int] = {}
        for e, (a, b) in enumerate(self.edges.tolist()):
            adj[a].append((b, e))
            adj[b].append((a, e))
            index[(a, b)] = index[(b, a)] = e
        object.__setattr__(self, "_adjacency", [np.asarray(r, dtype=np.int64).reshape(-1, 2) for r in adj])
        object.__setattr__(self, "_edge_index", index)


# ----------------------------------------------------------------------------- generation

BLOCK_PITCH = (40.0, 80.0)  # metres between neighbouring street centre lines
CROSSING_PENALTY = 6.0  # metres added to a crosswalk's cost: walkers avoid needless crossings
STYLE_DIM = 16


def _sidewalk_graph(xs: np.ndarray, zs: np.ndarray, inset: float):
    """Corner nodes (4 per block, counter-clockwise from the block's (x0, z0) corner), face edges
    (block b's face f joins corners f and f+1: faces are south, east, north, west), crosswalks."""
    nb = len(xs) - 1
    bi, bj = np.meshgrid(np.arange(nb), np.arange(nb), indexing="ij")
    bi, bj = bi.ravel(), bj.ravel()  # block index = i * nb + j
    x0, x1 = xs[bi] + inset, xs[bi + 1] - inset
    z0, z1 = zs[bj] + inset, zs[bj + 1] - inset
    nodes = np.stack([np.stack([x0, z0], 1), np.stack([x1, z0], 1),
                      np.stack([x1, z1], 1), np.stack([x0, z1], 1)], axis=1).reshape(-1, 2)
    base = 4 * np.arange(nb * nb)
    faces = np.stack([base + np.arange(4)[:, None], base + (np.arange(4)[:, None] + 1) % 4], -1)
    faces = faces.transpose(1, 0, 2).reshape(-1, 2)  # edge 4*b + f
    cross = []
    for i in range(nb):
        for j in range(nb):
            b = 4 * (i * nb + j)
            if i + 1 < nb:  # across the street x = xs[i+1]: east corners -> west corners of block (i+1, j)
                e = 4 * ((i + 1) * nb + j)
                cross += [(b + 1, e + 0), (b + 2, e + 3)]
            if j + 1 < nb:  # across the street z = zs[j+1]: north corners -> south corners of block (i, j+1)
                n = 4 * (i * nb + j + 1)
                cross += [(b + 3, n + 0), (b + 2, n + 1)]
    edges = np.concatenate([faces, np.asarray(cross, dtype=np.int64).reshape(-1, 2)]).astype(np.int64)
    return nodes, edges


def _all_pairs(n: int, edges: np.ndarray, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Floyd-Warshall over an undirected graph, vectorised per pivot: (cost, next hop)."""
    d = np.full((n, n), np.inf)
    nxt = np.tile(np.arange(n), (n, 1))
    np.fill_diagonal(d, 0.0)
    a, b = edges[:, 0], edges[:, 1]
    d[a, b] = d[b, a] = cost
    for k in range(n):
        via = d[:, k:k + 1] + d[k:k + 1, :]
        better = via < d
        d = np.where(better, via, d)
        nxt = np.where(better, nxt[:, k:k + 1], nxt)
    return d, nxt


def _place_landmarks(rng: np.random.Generator, nodes: np.ndarray, n_faces: int, spacing: float,
                     facade_shift: float) -> Landmarks:
    """Landmarks along every block face, gaps ~ spacing * U(0.5, 1.5), never overlapping."""
    free_classes = np.flatnonzero([c.free for c in CLASSES])
    facade_classes = np.flatnonzero([not c.free for c in CLASSES])
    rows = []
    for e in range(n_faces):
        a, b = nodes[4 * (e // 4) + e % 4], nodes[4 * (e // 4) + (e % 4 + 1) % 4]
        length = float(np.linalg.norm(b - a))
        t = (b - a) / length
        normal = np.array([t[1], -t[0]])  # faces run counter-clockwise: right of travel is outward
        pos, end, misses = 3.0 + rng.uniform(0, spacing / 2), 2.0, 0
        while misses < 3:  # a wide class that does not fit gets two more draws before the face ends
            free = rng.random() < FREE_SHARE
            c = int(rng.choice(free_classes if free else facade_classes))
            width = CLASSES[c].size[0]
            centre = max(pos, end + 1.0 + width / 2)
            if centre + width / 2 > length - 2.0:
                misses += 1
                continue
            rows.append((e, centre, c, normal, a + t * centre, free))
            end = centre + width / 2
            pos = centre + spacing * rng.uniform(0.5, 1.5)
    n = len(rows)
    cls = np.asarray([r[2] for r in rows], dtype=np.int64)
    free = np.asarray([r[5] for r in rows], dtype=bool)
    normal = np.stack([r[3] for r in rows])
    # Facade landmarks stand on the facade line (half a sidewalk outward of the walking line);
    # free-standing ones on the sidewalk just inside it.
    xz = np.stack([r[4] for r in rows]) - normal * np.where(free, facade_shift - 0.8, facade_shift)[:, None]
    material = np.asarray([rng.choice([MATERIALS.index(m) for m in CLASSES[c].materials]) for c in cls])
    detail = np.asarray([rng.choice([DETAILS.index(d) for d in CLASSES[c].details])
                         if CLASSES[c].details and rng.random() < 0.6 else -1 for c in cls])
    return Landmarks(
        xz=xz, normal=np.where(free[:, None], 0.0, normal), free=free, cls=cls,
        color=rng.integers(0, len(COLORS), n), material=material.astype(np.int64),
        style=np.where(rng.random(n) < 0.6, rng.integers(0, len(STYLES), n), -1),
        detail=detail.astype(np.int64), name=rng.integers(0, len(NAME_PREFIXES), n),
        size=np.asarray([CLASSES[c].size for c in cls], dtype=np.float64) * rng.uniform(0.85, 1.15, (n, 1)),
        edge=np.asarray([r[0] for r in rows], dtype=np.int64),
        along=np.asarray([r[1] for r in rows], dtype=np.float64),
    )


def _place_pedestrians(rng: np.random.Generator, xs, zs, walk_inset: float, sidewalk: float,
                       per_block: float) -> Pedestrians:
    nb = len(xs) - 1
    counts = rng.poisson(per_block, nb * nb)
    block = np.repeat(np.arange(nb * nb), counts)
    q = len(block)
    inset = walk_inset + rng.uniform(-0.3, 0.3, q) * sidewalk  # anywhere across the sidewalk
    i, j = block // nb, block % nb
    rect = np.stack([xs[i] + inset, zs[j] + inset, xs[i + 1] - inset, zs[j + 1] - inset], axis=1)
    perimeter = 2 * (rect[:, 2] - rect[:, 0] + rect[:, 3] - rect[:, 1])
    speed = rng.uniform(0.8, 1.6, q) * rng.choice([-1.0, 1.0], q)
    return Pedestrians(rect=rect, speed=speed, phase=rng.uniform(0, 1, q) * perimeter)


def generate_city(name: str, rng: np.random.Generator, *, blocks: int, landmark_spacing: float,
                  pedestrians_per_block: float) -> City:
    """A fresh city from ``rng``: street spacing, widths, landmarks and pedestrians all vary."""
    road_half = float(rng.uniform(4.0, 6.0))
    sidewalk = float(rng.uniform(3.0, 4.5))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*BLOCK_PITCH, blocks))])
    zs = np.concatenate([[0.0], np.cumsum(rng.uniform(*BLOCK_PITCH, blocks))])
    walk_inset = road_half + sidewalk / 2
    nodes, edges = _sidewalk_graph(xs, zs, walk_inset)
    edge_len = np.linalg.norm(nodes[edges[:, 1]] - nodes[edges[:, 0]], axis=1)
    n_faces = 4 * blocks * blocks
    # Crossing costs extra; a small jitter breaks the grid's many equal-cost ties reproducibly.
    cost = edge_len + np.where(np.arange(len(edges)) >= n_faces, CROSSING_PENALTY, 0.0)
    cost = cost + rng.uniform(0.0, 0.5, len(edges))
    route_cost, next_hop = _all_pairs(len(nodes), edges, cost)
    landmarks = _place_landmarks(rng, nodes, n_faces, landmark_spacing, sidewalk / 2)
    pedestrians = _place_pedestrians(rng, xs, zs, walk_inset, sidewalk, pedestrians_per_block)
    style = rng.normal(size=(blocks * blocks, STYLE_DIM)) / np.sqrt(STYLE_DIM)
    return City(name=name, xs=xs, zs=zs, road_half=road_half, sidewalk=sidewalk, nodes=nodes,
                edges=edges, edge_len=edge_len, route_cost=route_cost, next_hop=next_hop,
                landmarks=landmarks, pedestrians=pedestrians, block_style=style)
