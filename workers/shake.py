"""The shake and twist sequence that ends a held PyBullet trial, and the measures of the
object in the hand it uses: whether it is held, its slip and its rotation.
"""

from __future__ import annotations

import numpy as np

from gmd.workers.trials import TIME_STEP, TrialParams


def rotation_angle(quat_a, quat_b, p) -> float:
    """Angle of the rotation between two orientations, radians."""
    diff = p.getDifferenceQuaternion(quat_a, quat_b)
    w = min(1.0, abs(diff[3]))
    return float(2.0 * np.arccos(w))


def held_in_hand(world, reference, params: TrialParams) -> tuple[bool, float, float]:
    """Whether both fingers still hold the object, and its slip (m) and rotation (rad)
    in the hand since ``reference`` (the object's pose in the hand frame).

    ``world`` is the ``PhysicsWorld`` running the trial.
    """
    p, c, hand, obj = world.p, world.client, world.hand, world.object
    relative = p.multiplyTransforms(
        *p.invertTransform(*p.getBasePositionAndOrientation(hand, physicsClientId=c)),
        *p.getBasePositionAndOrientation(obj, physicsClientId=c),
    )
    slip = float(np.linalg.norm(np.subtract(relative[0], reference[0])))
    turn = rotation_angle(reference[1], relative[1], p)
    touching = all(
        p.getContactPoints(hand, obj, finger, -1, physicsClientId=c) for finger in world.fingers
    )
    return bool(touching and slip < params.held_slip), slip, turn


def shake_sequence(world, top, phi: float, params: TrialParams, held: bool) -> dict[str, float]:
    """Translational shake of rising amplitude, then twists, from the hold pose.

    Parameters
    ----------
    world : PhysicsWorld, its trial at the end of the hold
    top : (3,) float64, metres, the hand's position in the hold (unused when not ``held``)
    phi : float, radians, the grasp axis angle from world +x
    held : bool, whether the trial held the object; if not, nothing is run

    Returns
    -------
    metrics : dict of float, the SHAKE_METRICS

    Raises
    ------
    TrialInvalid
        through the world's step and checks, as in every other phase of the trial.
    """
    if not held:
        return {
            "shake_rotation": np.nan,
            "shake_slip": np.nan,
            "twist_success": 0.0,
            "max_shake_level": 0.0,
        }
    p, c = world.p, world.client
    base = p.getQuaternionFromEuler([0, 0, phi])
    reference = p.multiplyTransforms(
        *p.invertTransform(*p.getBasePositionAndOrientation(world.hand, physicsClientId=c)),
        *p.getBasePositionAndOrientation(world.object, physicsClientId=c),
    )

    def pose(offset, orientation=base) -> None:
        position = np.add(top, offset).tolist()
        p.changeConstraint(world.constraint, position, orientation, maxForce=1e4, physicsClientId=c)
        world._step(params)

    period = max(2, round(1.0 / (params.shake_frequency * TIME_STEP)))
    levels, slip, turn = 0, 0.0, 0.0
    for amplitude in params.shake_amplitudes:
        for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
            for k in range(1, period + 1):
                pose(np.multiply(axis, amplitude * np.sin(2 * np.pi * k / period)))
        held, slip, turn = held_in_hand(world, reference, params)
        if not held:
            break
        levels += 1
    world._check(params, "the shake")
    shaken = levels == len(params.shake_amplitudes)
    twisted = False
    if shaken:
        axis_world = (np.cos(phi), np.sin(phi), 0.0)
        for twist_axis in ((0.0, 0.0, 1.0), axis_world):
            for k in [*range(1, params.twist_steps + 1), *range(params.twist_steps, -1, -1)]:
                angle = params.twist_angle * k / params.twist_steps
                twist = p.getQuaternionFromAxisAngle(twist_axis, angle)
                pose((0.0, 0.0, 0.0), p.multiplyTransforms([0, 0, 0], twist, [0, 0, 0], base)[1])
        twisted = held_in_hand(world, reference, params)[0]
        world._check(params, "the twists")
    return {
        "shake_rotation": turn,
        "shake_slip": slip,
        "twist_success": float(twisted),
        "max_shake_level": float(levels),
    }
