"""A minimal entity container: what the IK system needs from an engine, and no more.

Entities are ints; each holds at most one component per class (looked up by exact class).
``World.terrain`` is the scene's ground (a :class:`~meep_ik.terrain.Terrain` or None);
systems added with :meth:`World.add_system` run in add order on :meth:`World.update`.
Adding or removing an entity or a component bumps a change counter that the IK system's
cache reads (it then looks its entities up again).
"""
from __future__ import annotations

from ..terrain import Terrain
from ._epoch import touch_world

__all__ = ["World"]


class World:
    """Entities, their components, the terrain and the systems of one scene."""

    def __init__(self, terrain=None):
        self.terrain = terrain
        self._entities = {}       # entity -> {component class: component}, creation order
        self._next = 0
        self.systems = []

    @property
    def terrain(self):
        return self._terrain

    @terrain.setter
    def terrain(self, t):
        if t is not None and not isinstance(t, Terrain):
            raise TypeError(f"terrain: expected a meep_ik.Terrain or None, got {type(t).__name__}")
        self._terrain = t

    def create_entity(self, *components) -> int:
        """A new entity holding ``components``; returns its id."""
        e = self._next
        self._next += 1
        self._entities[e] = {}
        touch_world()
        for c in components:
            self.add_component(e, c)
        return e

    def _get(self, entity):
        try:
            return self._entities[entity]
        except KeyError:
            raise ValueError(f"entity: {entity!r} is not an entity of this world") from None

    def add_component(self, entity, component):
        """Attach ``component`` (replacing one of the same class)."""
        if isinstance(component, type):
            raise TypeError("component: pass an instance, not a class")
        self._get(entity)[type(component)] = component
        touch_world()
        return component

    def get_component(self, entity, cls):
        """The entity's component of class ``cls``, or None."""
        return self._get(entity).get(cls)

    def remove_component(self, entity, cls):
        comps = self._get(entity)
        touch_world()
        return comps.pop(cls, None)

    def remove_entity(self, entity):
        self._get(entity)
        del self._entities[entity]
        touch_world()

    def __contains__(self, entity):
        return entity in self._entities

    def __len__(self):
        return len(self._entities)

    def query(self, *classes):
        """``(entity, component, ...)`` for every entity holding all ``classes``, in creation
        order (a list: safe to change the world while using it)."""
        out = []
        for e, comps in self._entities.items():
            try:
                out.append((e,) + tuple(comps[c] for c in classes))
            except KeyError:
                continue
        return out

    def add_system(self, system):
        """Add ``system`` (anything with ``update(dt)``); sets ``system.world``; returns it.
        A system serves one world: one still in another world's ``systems`` is a
        ``ValueError`` (make one system per world)."""
        if not callable(getattr(system, "update", None)):
            raise TypeError("system: expected an object with an update(dt) method")
        other = getattr(system, "world", None)
        # (found by a review: the old world's update then solved the new world's entities)
        if (isinstance(other, World) and other is not self
                and any(s is system for s in other.systems)):
            raise ValueError("system: already added to another World (it solves the world it "
                             "was added to last); make one system per world, or remove it from "
                             "the other world's systems first")
        system.world = self
        self.systems.append(system)
        return system

    def update(self, dt):
        """Run every system's ``update(dt)``, in add order."""
        for s in self.systems:
            s.update(dt)
