"""A floating parallel-jaw gripper: a palm and two box fingers on prismatic joints.

The gripper is one PyBullet multibody held by a fixed constraint to a moving target pose
(docs/design.md §9), so it pushes and grasps with bounded forces instead of being teleported
through objects. Its base frame is the tool point: the centre between the fingertips. Local x is
the jaw axis (the fingers close along it), so yaw = the action's angle puts the jaw at that
angle. Finger joint q is each finger's offset from the centre: the opening is 2 q.
Geometry (metres): fingers 1 cm thick (along the jaw), 2 cm wide, 6 cm long, opening 0..9 cm.
"""

from __future__ import annotations

import math
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

Vec3 = Tuple[float, float, float]

DT = 1.0 / 240.0
FINGER_THICKNESS = 0.01
FINGER_WIDTH = 0.02
FINGER_LENGTH = 0.06
MAX_HALF_OPENING = 0.045  # q of a fully open finger
FINGER_FORCE = 10.0  # N; much stronger and the fingers tunnel through thin blocks
FINGER_SPEED = 0.25  # m/s
FINGER_FRICTION = 1.0
ARM_FORCE = 25.0  # N, the constraint's limit: enough to push a row of blocks, not to crush one
MIN_HOLD_WIDTH = 0.002  # m: closed tighter than this, the fingers hold nothing


class Gripper:
    """The gripper body in one PyBullet client; motion helpers step the simulation."""

    def __init__(self, p: Any, client: int, park: Vec3) -> None:
        self._p = p
        self._cid = client
        self.park_position = park
        t, w, L = FINGER_THICKNESS, FINGER_WIDTH, FINGER_LENGTH
        kw = {"physicsClientId": client}
        palm_half = (MAX_HALF_OPENING + t + 0.005, 0.015, 0.01)
        palm_col = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=palm_half, collisionFramePosition=(0, 0, L + 0.01), **kw
        )
        palm_vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=palm_half,
            visualFramePosition=(0, 0, L + 0.01),
            rgbaColor=(0.3, 0.3, 0.35, 1),
            **kw,
        )
        fingers_col: List[int] = []
        fingers_vis: List[int] = []
        for side in (1.0, -1.0):
            frame = (side * t / 2, 0.0, L / 2)
            fingers_col.append(
                p.createCollisionShape(
                    p.GEOM_BOX, halfExtents=(t / 2, w / 2, L / 2), collisionFramePosition=frame, **kw
                )
            )
            fingers_vis.append(
                p.createVisualShape(
                    p.GEOM_BOX,
                    halfExtents=(t / 2, w / 2, L / 2),
                    visualFramePosition=frame,
                    rgbaColor=(0.6, 0.6, 0.65, 1),
                    **kw,
                )
            )
        self.body: int = p.createMultiBody(
            baseMass=0.2,
            baseCollisionShapeIndex=palm_col,
            baseVisualShapeIndex=palm_vis,
            basePosition=park,
            linkMasses=[0.02, 0.02],
            linkCollisionShapeIndices=fingers_col,
            linkVisualShapeIndices=fingers_vis,
            linkPositions=[(0, 0, 0), (0, 0, 0)],
            linkOrientations=[(0, 0, 0, 1), (0, 0, 0, 1)],
            linkInertialFramePositions=[(0, 0, 0), (0, 0, 0)],
            linkInertialFrameOrientations=[(0, 0, 0, 1), (0, 0, 0, 1)],
            linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_PRISMATIC, p.JOINT_PRISMATIC],
            linkJointAxis=[(1, 0, 0), (-1, 0, 0)],
            **kw,
        )
        for link in (0, 1):
            p.changeDynamics(self.body, link, lateralFriction=FINGER_FRICTION, **kw)
        self._constraint: int = p.createConstraint(
            self.body, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), park, **kw
        )
        self._target: Vec3 = park
        self._orn: Tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
        self.teleport(park, 0.0, MAX_HALF_OPENING)

    # -- state -------------------------------------------------------------------------------
    def position(self) -> Vec3:
        pos, _ = self._p.getBasePositionAndOrientation(self.body, physicsClientId=self._cid)
        return (float(pos[0]), float(pos[1]), float(pos[2]))

    def opening(self) -> float:
        """Distance between the finger inner faces, metres."""
        q = [self._p.getJointState(self.body, j, physicsClientId=self._cid)[0] for j in (0, 1)]
        return float(q[0] + q[1])

    def held_body(self, candidates: Sequence[int]) -> Optional[int]:
        """The body touched by both fingers (the highest if several), else None."""
        touching: List[set] = []
        for link in (0, 1):
            pts = self._p.getContactPoints(bodyA=self.body, linkIndexA=link, physicsClientId=self._cid)
            touching.append({c[2] for c in pts if c[2] in candidates})
        both = touching[0] & touching[1]
        if not both:
            return None
        z = {b: self._p.getBasePositionAndOrientation(b, physicsClientId=self._cid)[0][2] for b in both}
        return max(sorted(both), key=lambda b: z[b])

    # -- motion ------------------------------------------------------------------------------
    def teleport(self, position: Vec3, yaw: float, half_opening: float) -> None:
        """Place the gripper in free space (never used near objects): pose, fingers, target."""
        p, kw = self._p, {"physicsClientId": self._cid}
        self._orn = tuple(p.getQuaternionFromEuler((0.0, 0.0, yaw)))  # type: ignore[assignment]
        p.resetBasePositionAndOrientation(self.body, position, self._orn, **kw)
        p.resetBaseVelocity(self.body, (0, 0, 0), (0, 0, 0), **kw)
        for j in (0, 1):
            p.resetJointState(self.body, j, half_opening, 0.0, **kw)
        self.set_fingers(half_opening)
        self._target = tuple(float(v) for v in position)  # type: ignore[assignment]
        p.changeConstraint(self._constraint, self._target, self._orn, maxForce=ARM_FORCE, **kw)

    def set_fingers(self, half_opening: float) -> None:
        """Drive both fingers towards ``half_opening`` with the finger force limit."""
        for j in (0, 1):
            self._p.setJointMotorControl2(
                self.body,
                j,
                self._p.POSITION_CONTROL,
                targetPosition=half_opening,
                force=FINGER_FORCE,
                maxVelocity=FINGER_SPEED,
                physicsClientId=self._cid,
            )

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._p.stepSimulation(physicsClientId=self._cid)

    def move(self, target: Vec3, speed: float, stop_when_blocked: bool = False, settle: int = 8) -> Vec3:
        """Move the constraint target in a straight line at ``speed`` m/s, stepping the world.

        With ``stop_when_blocked`` the motion ends where the gripper lags its target by more than
        1 cm (it rests on something), and the target is pulled back there so the arm stops
        pressing. Returns the final target.
        """
        start = np.asarray(self._target, dtype=np.float64)
        goal = np.asarray(target, dtype=np.float64)
        steps = max(int(math.ceil(np.linalg.norm(goal - start) / (speed * DT))), 1)
        for i in range(1, steps + 1):
            self._target = tuple((start + (goal - start) * (i / steps)).tolist())  # type: ignore[assignment]
            self._p.changeConstraint(
                self._constraint, self._target, self._orn, maxForce=ARM_FORCE, physicsClientId=self._cid
            )
            self._p.stepSimulation(physicsClientId=self._cid)
            if stop_when_blocked:
                actual = np.asarray(self.position())
                if np.linalg.norm(actual - np.asarray(self._target)) > 0.01:
                    self._target = tuple(actual.tolist())  # type: ignore[assignment]
                    self._p.changeConstraint(
                        self._constraint,
                        self._target,
                        self._orn,
                        maxForce=ARM_FORCE,
                        physicsClientId=self._cid,
                    )
                    break
        self.step(settle)
        return self._target
