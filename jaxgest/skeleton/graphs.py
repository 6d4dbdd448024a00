"""Skeleton graphs for graph convolutions: the spatial-configuration adjacency of every layout jaxgest reads.

``spatial_adjacency(edges, center)`` is the "spatial" partition of ST-GCN (Yan et al. 2018) as
PYSKL builds it (``pyskl/utils/graph.py``: ``Graph(layout, mode='spatial')``): three (J, J)
subsets, the self links, the inward edges (towards the graph's centre) and the outward edges,
each column-normalised by its in-degree. For NTU-25 with centre SpineShoulder this is exactly
PYSKL's ``nturgb+d`` graph (its 24 inward pairs are the tree below, oriented to joint 21).

Every layout of ``jaxgest.skeleton.layouts`` has its graph (numpy only), by the same name:

- ``NTU25``: NTU RGB+D / Kinect v2, 25 joints, centre SpineShoulder (PYSKL ``nturgb+d``).
- ``MSR20``: Kinect v1, 20 joints in MSR Action3D's file order, centre ShoulderCenter ("Neck").
- ``BODY_25``: OpenPose BODY_25, centre Neck; ``COCO``: OpenPose COCO-18, centre Neck (PYSKL ``openpose``).
- ``OPENPOSE50``: the online 50-point vector (BODY_25/COCO keypoints 0-7, left hand 21, right
  hand 21): each hand's wrist point joined to the body's wrist, centre Neck; ``HAND21``: one hand, centre the wrist.
- a custom layout: a parent list (``parents[j]`` = the joint j hangs from; the root is its own
  parent), e.g. from a dataset manifest; centre = the root unless given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from jaxgest.errors import UserError
from jaxgest.skeleton import layouts as skeleton


class GraphError(UserError):
    """A layout or parent list that does not describe a connected skeleton tree."""


@dataclasses.dataclass(frozen=True)
class Graph:
    """A skeleton as a graph: J joints, undirected bone edges, the centre joint."""

    name: str
    num_joints: int
    edges: tuple[tuple[int, int], ...]
    center: int

    def inward(self) -> tuple[tuple[int, int], ...]:
        """Every edge as (joint, its neighbour one step closer to the centre)."""
        neighbours: dict[int, list[int]] = {j: [] for j in range(self.num_joints)}
        for a, b in self.edges:
            neighbours[a].append(b)
            neighbours[b].append(a)
        toward, frontier = {self.center: self.center}, [self.center]
        while frontier:  # breadth first from the centre: each joint's first-reached neighbour is its inward one
            nxt = []
            for j in frontier:
                for n in sorted(neighbours[j]):
                    if n not in toward:
                        toward[n] = j
                        nxt.append(n)
            frontier = nxt
        if len(toward) != self.num_joints:
            missing = sorted(set(range(self.num_joints)) - set(toward))
            raise GraphError(f"graph {self.name!r}: joints {missing} are not connected to the centre {self.center}")
        return tuple((j, toward[j]) for j in range(self.num_joints) if j != self.center)


def from_parents(parents: Sequence[int], name: str = "custom", center: int | None = None) -> Graph:
    """The graph of a kinematic tree given as a parent list (the root is its own parent)."""
    parents = [int(p) for p in parents]
    j = len(parents)
    roots = [i for i, p in enumerate(parents) if i == p]
    bad = [i for i, p in enumerate(parents) if not 0 <= p < j]
    if bad or len(roots) != 1:
        raise GraphError(
            f"graph {name!r}: a parent list needs every parent in 0..{j - 1} and one root (its own parent); "
            f"got parents out of range at {bad}, roots {roots}"
        )
    center = roots[0] if center is None else center
    if not 0 <= center < j:
        raise GraphError(f"graph {name!r}: centre {center} is not a joint of {j}")
    return Graph(name, j, tuple((i, p) for i, p in enumerate(parents) if i != p), center)


def layout_graph(layout: skeleton.Layout | str) -> Graph:
    """The graph of a layout (a ``jaxgest.skeleton.layouts.Layout`` or its name): its bones, centred on its
    ``graph_center``."""
    layout = skeleton.by_name(layout) if isinstance(layout, str) else layout
    return from_parents(layout.parents, layout.name, center=layout.graph_center)


def spatial_adjacency(graph: Graph) -> np.ndarray:
    """(3, J, J) float32: self links, inward and outward edges, each column-normalised (PYSKL ``mode='spatial'``)."""
    j = graph.num_joints
    inward = graph.inward()

    def edge_matrix(links):
        a = np.zeros((j, j), np.float64)
        for src, dst in links:
            a[dst, src] = 1.0
        return a

    def normalise(a):  # A @ diag(1 / column sums), columns without an edge stay zero
        deg = a.sum(0)
        return a @ np.diag(np.where(deg > 0, 1.0 / np.maximum(deg, 1e-12), 0.0))

    identity = edge_matrix([(i, i) for i in range(j)])
    return np.stack(
        [identity, normalise(edge_matrix(inward)), normalise(edge_matrix([(b, a) for a, b in inward]))]
    ).astype(np.float32)
