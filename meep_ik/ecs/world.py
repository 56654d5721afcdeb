"""A minimal entity container: what the IK system needs from an engine, and no more.

Entities are ints; each holds at most one component per class.  A subclass of
:class:`~meep_ik.ecs.Mesh` or :class:`~meep_ik.ecs.InverseKinematics` counts as that
component (it replaces the entity's Mesh, and ``query(Mesh)`` finds it; ``query`` of the
subclass finds only those); any other component is looked up by its exact class.
``World.terrain`` is the scene's ground (a :class:`~meep_ik.terrain.Terrain` or None);
systems added with :meth:`World.add_system` run in add order on :meth:`World.update`.
Adding or removing an entity or a component bumps a change counter that the IK system's
cache reads (it then looks its entities up again).
"""
from __future__ import annotations

from ..terrain import Terrain
from ._epoch import touch_world
from .components import InverseKinematics, Mesh

_BASES = (Mesh, InverseKinematics)


def _key(cls):
    """The slot a component class fills: Mesh / InverseKinematics for their subclasses (a
    SkinnedMesh entity was silently left out of the IK system's query(Mesh); found by a
    review), else the class itself (anything that is not a class: itself, found nowhere)."""
    if isinstance(cls, type):
        for base in _BASES:
            if issubclass(cls, base):
                return base
    return cls


def _pick(comps, cls, key):
    """The component in slot ``key`` if it is a ``cls`` (``key`` = ``_key(cls)``); KeyError
    otherwise.  Only a subclass of a base needs the isinstance test: the slot of any other
    class holds exactly that class, a base's holds a base."""
    c = comps[key]
    if key is not cls and not isinstance(c, cls):
        raise KeyError(cls)
    return c


__all__ = ["World"]


class World:
    """Entities, their components, the terrain and the systems of one scene."""

    def __init__(self, terrain=None):
        self.terrain = terrain
        self._entities = {}       # entity -> {slot (_key of its class): component}, creation order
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
        """Attach ``component``, replacing the entity's component in that slot (its class;
        Mesh / InverseKinematics for their subclasses)."""
        if isinstance(component, type):
            raise TypeError("component: pass an instance, not a class")
        self._get(entity)[_key(type(component))] = component
        touch_world()
        return component

    def get_component(self, entity, cls):
        """The entity's component of class ``cls`` (or of a subclass, for Mesh /
        InverseKinematics), or None."""
        try:
            return _pick(self._get(entity), cls, _key(cls))
        except (KeyError, TypeError):      # (TypeError: an unhashable cls)
            return None

    def remove_component(self, entity, cls):
        """Remove and return the entity's component of class ``cls`` (as
        :meth:`get_component` finds it), or None."""
        comps = self._get(entity)
        key = _key(cls)
        try:
            _pick(comps, cls, key)
        except (KeyError, TypeError):
            return None
        touch_world()
        return comps.pop(key)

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
        keys = tuple(map(_key, classes))
        out = []
        if keys == classes:                 # every class its own slot: lookups only
            for e, comps in self._entities.items():
                try:
                    out.append((e,) + tuple(comps[k] for k in keys))
                except (KeyError, TypeError):
                    continue
            return out
        for e, comps in self._entities.items():
            try:
                out.append((e,) + tuple(_pick(comps, c, k) for c, k in zip(classes, keys)))
            except (KeyError, TypeError):
                continue
        return out

    def __setstate__(self, state):
        # a world pickled before subclasses of Mesh / InverseKinematics filled their base's
        # slot keeps them under their own class: moved to the slot (the base's own
        # component, if the entity held both, stays)
        self.__dict__.update(state)
        for comps in self._entities.values():
            for cls in [c for c in comps if _key(c) is not c]:
                comps.setdefault(_key(cls), comps[cls])
                del comps[cls]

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
