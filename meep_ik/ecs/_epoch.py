"""Change counters that let :class:`~meep_ik.ecs.InverseKinematicsSystem` keep its per-frame
work (checks, chains, problem rows, parameter arrays) between updates.

Every setter that can change what the system builds from the components bumps one of these
process-wide counters (only when the value really changes, so an engine that writes the same
flag every frame keeps the caches).  The system compares them with the values its cache was
built at: equal counters mean nothing it cached can have changed.  Global, not per world: a
change anywhere makes every system re-check (never stale; the re-check walks every entity of
its world, ~4-7 ms for 1,000 humanoids, though only changed entities are resolved again: a
process running several worlds pays it in each for edits made in any).

* ``world``: an entity or component added / removed (:class:`~meep_ik.ecs.World`): the
  system looks its entities up again.
* ``view``: a ``Mesh.in_view`` flag changed: which entities take part.
* ``buffers``: ``Mesh.animated`` / ``Mesh.pose`` or a :class:`~meep_ik.ecs.Pose` array
  assigned: which buffers an entity uses (and the checks they passed).
* ``fields``: a constraint's ``effector``, ``solver`` or ``axis`` (its chain, its axis); the
  constraint also keeps the value in ``_gen``, so only the entities holding it are redone.
* ``params``: a constraint's ``offset``, ``distance``, ``strength`` or ``limit`` (only the
  per-problem parameter arrays are rebuilt).
* ``lists``: an ``InverseKinematics.constraints`` list changed (appended to, an item set or
  deleted, sorted, ... or the attribute assigned): the system compares the lists' contents
  with what it cached, element by element, only then.

What is not counted is read every update: the animated pose values, ``Mesh.position`` /
``rotation``, ``World.terrain``.
"""

__all__ = ["EPOCH", "touch_world", "touch_view", "touch_buffers", "touch_fields", "touch_params",
           "touch_lists"]


class _Counters:
    __slots__ = ("world", "view", "buffers", "fields", "params", "lists")

    def __init__(self):
        self.world = self.view = self.buffers = self.fields = self.params = self.lists = 0


EPOCH = _Counters()


def touch_world():
    EPOCH.world += 1


def touch_view():
    EPOCH.view += 1


def touch_buffers():
    EPOCH.buffers += 1


def touch_fields():
    """Bump ``fields``; returns the new value (the changed constraint's ``_gen``)."""
    EPOCH.fields += 1
    return EPOCH.fields


def touch_params():
    EPOCH.params += 1


def touch_lists():
    EPOCH.lists += 1
