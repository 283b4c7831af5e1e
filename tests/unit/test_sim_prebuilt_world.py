"""A kept world (the fork server's) drives exactly as a new one, is taken once, a forked child
takes its parent's copy instead of building its own, and the rest are let go."""

from __future__ import annotations

import dataclasses
import multiprocessing

import numpy as np
import pybullet as p

from server.sim import make_task, world
from server.sim.simulation import Simulation
from server.sim.vehicle import VX, YAW, X, Y


def into_the_wall(sim: Simulation) -> np.ndarray:
    """States of a drive that hits the left barrier and scrapes along it."""
    x, y, yaw = sim.task.pose_at(200.0)
    state = np.zeros(7)
    state[X], state[Y], state[YAW], state[VX] = x, y, yaw + 0.6, 25.0
    sim.reset(options={"state": state})
    out = [sim.step([0.2, 0.8, 0.0]).state for _ in range(180)]
    assert sim.collisions >= 1  # the drive does touch the wall
    return np.array(out)


def test_a_kept_world_drives_as_a_new_one_and_is_taken_once() -> None:
    used = Simulation(make_task("racing"))
    into_the_wall(used)  # a world that has been driven (the fork server's warm-up)
    used.world.place_ego(10.0, 10.0, 1.0)
    kept = used.world
    world.keep(kept)
    taken = Simulation(make_task("racing"))
    fresh = Simulation(make_task("racing"))  # nothing left to take: its own world
    try:
        assert taken.world is kept and fresh.world is not kept
        assert world._kept == {}
        pos = p.getBasePositionAndOrientation(kept.ego, physicsClientId=kept.cid)[0]
        assert pos == world.PARKED
        np.testing.assert_array_equal(into_the_wall(taken), into_the_wall(fresh))
        assert taken.collisions == fresh.collisions
    finally:
        taken.close()
        fresh.close()


def test_release_kept_closes_what_was_not_taken() -> None:
    sims = [Simulation(make_task(t)) for t in ("racing", "parking", "parking")]
    cids = [sim.world.cid for sim in sims]
    for sim in sims:
        world.keep(sim.world)
    assert [p.isConnected(c) for c in cids] == [1, 1, 0]  # a second of one geometry: closed
    assert len(world._kept) == 2
    world.release_kept()
    assert world._kept == {}
    assert not any(p.isConnected(c) for c in cids)


def test_the_physics_key_ignores_what_is_only_drawn() -> None:
    g = make_task("parking").geometry()
    assert world.physics_key(dataclasses.replace(g, markings=[])) == world.physics_key(g)
    moved = dataclasses.replace(g.boxes[0], x=g.boxes[0].x + 0.01)
    other = dataclasses.replace(g, boxes=[moved, *g.boxes[1:]])
    assert world.physics_key(other) != world.physics_key(g)
    assert world.physics_key(make_task("racing").geometry()) != world.physics_key(g)


def _child(geometry: world.WorldGeometry, out: object) -> None:
    w = world.open_world(geometry)
    out.send((w.cid, len(w.contacts(*geometry.boxes[0].corners().mean(axis=0), 0.0)) > 0))


def test_a_forked_child_takes_its_parents_world() -> None:
    geometry = make_task("parking").geometry()
    sim = Simulation(make_task("parking"))
    world.keep(sim.world)
    parent_cid = sim.world.cid
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child, args=(geometry, send))
    child.start()
    cid, touching = recv.recv()
    child.join(30)
    assert child.exitcode == 0
    assert cid == parent_cid  # the parent's client, not a new one
    assert touching  # and its bodies answer: a car inside a parked car touches it
    # the parent still holds its own (the child took its copy)
    world.open_world(geometry).close()
