"""The PyBullet plant: a team of NMMs with wheel-ground contact carrying a rigid object.

Each world owns one :class:`pybullet_utils.bullet_client.BulletClient` (several worlds coexist
in one process), in DIRECT mode unless ``gui=True``. Per control period the commanded
task-/null-space accelerations are held while, at every physics substep, the decoupling layer
(:meth:`nmm_envs.sim.dynamics.NominalModel.decoupling_torques`) turns them into wheel and arm
torques from the measured joint state, applied in torque control.

What the plant has that the nominal model does not: finite contact stiffness and Coulomb
friction at the wheels (the nonholonomic constraint holds only through friction), a
frictionless caster, the object coupled to the EEs by point constraints (its inertia and any
disagreement between the robots load the arms), the disturbance, and torque saturation.

The object is held by ``JOINT_POINT2POINT`` constraints at the grasp points, with the EEs
starting exactly on them (see :func:`~nmm_envs.sim.world.place_team`). When a grasp's
constraint force exceeds ``config.grasp_force_limit`` every grasp is released, the object
falls, and ``grasp_intact`` turns False for good.

Sampling: contacts and grasp forces are read at every physics substep, not once per control
period. ``TeamState.contacts`` flags a contact that happened at any substep of the period and
counts those substeps (:mod:`nmm_envs.sim.pybullet_contacts`); ``TeamState.peak_grasp_force``
is each robot's largest grasp-force norm over the period's substeps (a grasp that broke reports
the force that broke it, above the limit), while ``grasp_force`` is the last substep's.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile

import numpy as np
import pybullet
from pybullet_utils import bullet_client

from .config import TeamInit, WorldConfig
from .display import gui_unavailable
from .fast_decoupling import TwoLinkDecoupler
from .pybullet_contacts import ContactAccumulator
from .rigid_fit import fit_rigid_2d, rigid_velocity_2d
from .robot import ROBOT_COLORS, robot_urdf
from .state import TeamState
from .world import World, place_team

__all__ = ["PyBulletWorld"]

_GRAVITY = 9.81


def _yaw(quat) -> float:
    x, y, z, w = quat
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class PyBulletWorld(World):
    """Multibody simulation of the team (the default backend).

    Parameters
    ----------
    config : WorldConfig
        Robot, object, obstacles, disturbance and rates.
    init : TeamInit
        Requested start state; the EEs are placed on the object's grasp points and bases out of
        reach are moved (see ``self.placement.adjustments``).
    gui : bool
        Open PyBullet's GUI instead of DIRECT mode.

    Raises
    ------
    RuntimeError
        ``gui=True`` where no display is available
        (:func:`~nmm_envs.sim.display.gui_unavailable`), before any window is opened.
    """

    backend = "pybullet"

    def __init__(self, config: WorldConfig, init: TeamInit, gui: bool = False):
        if gui and (reason := gui_unavailable()) is not None:
            raise RuntimeError(f"PyBullet's GUI cannot open: {reason}; use gui=False")
        super().__init__(config, init)
        self.placement = place_team(config, init, ees_on_grasp_points=True)
        self._client = None
        self._tmpdir = tempfile.TemporaryDirectory(prefix="nmm_envs_")
        try:
            self._build(gui)
        except BaseException:
            self.close()
            raise

    # -- construction ---------------------------------------------------------------------
    def _build(self, gui: bool) -> None:
        cfg, rp = self.config, self.config.robot
        c = bullet_client.BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        self._client = c
        c.setTimeStep(1.0 / cfg.physics_hz)
        c.setGravity(0, 0, -_GRAVITY)
        c.setPhysicsEngineParameter(
            deterministicOverlappingPairs=1, numSolverIterations=cfg.solver_iterations
        )
        self._bind_hot_calls()
        self._fast = TwoLinkDecoupler(self.model) if rp.n_arm_joints == 2 else None
        if gui:
            c.configureDebugVisualizer(pybullet.COV_ENABLE_GUI, 0)
        plane = c.createCollisionShape(pybullet.GEOM_PLANE)
        self._ground = c.createMultiBody(0, plane)
        c.changeDynamics(self._ground, -1, lateralFriction=1.0)

        n, k = self.n_robots, rp.n_arm_joints
        self._joint_ids = [0, 1] + list(range(3, 3 + k))
        self._ee_link = 3 + k
        self._arm_links = set(range(3, 4 + k))
        pl = self.placement
        axle = self.model.axle_from_base_point(pl.base_pos, pl.heading)
        arm = self.model.inverse_kinematics(pl.base_pos, pl.heading, pl.ee_pos, elbow=1.0)
        kin = self.model.kinematics(axle, pl.heading, arm, np.zeros((n, self.model.m)))
        thd = self.model.joint_velocities(kin, pl.ee_vel, pl.base_vel)
        self._robots = []
        for i in range(n):
            path = os.path.join(self._tmpdir.name, f"nmm_{i}.urdf")
            with open(path, "w") as fh:
                fh.write(robot_urdf(rp, color=ROBOT_COLORS[i % len(ROBOT_COLORS)]))
            quat = c.getQuaternionFromEuler([0, 0, pl.heading[i]])
            body = c.loadURDF(
                path,
                basePosition=[axle[i, 0], axle[i, 1], rp.wheel_radius],
                baseOrientation=quat,
                flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
            )
            self._robots.append(body)
            for link in range(-1, c.getNumJoints(body)):
                c.changeDynamics(
                    body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0
                )
            for link in (0, 1):
                c.changeDynamics(
                    body,
                    link,
                    lateralFriction=rp.wheel_friction,
                    spinningFriction=0.0,
                    rollingFriction=0.0,
                )
            c.changeDynamics(
                body, 2, lateralFriction=0.0, spinningFriction=0.0, rollingFriction=0.0
            )
            c.setJointMotorControlArray(
                body,
                self._joint_ids,
                pybullet.VELOCITY_CONTROL,
                forces=[0.0] * len(self._joint_ids),
            )
            for j, jid in enumerate(self._joint_ids):
                angle = 0.0 if j < 2 else arm[i, j - 2]
                c.resetJointState(body, jid, angle, thd[i, j])
            v = rp.wheel_radius * (thd[i, 0] + thd[i, 1]) / 2
            w = rp.wheel_radius * (thd[i, 0] - thd[i, 1]) / (2 * rp.half_track)
            h = np.array([math.cos(pl.heading[i]), math.sin(pl.heading[i])])
            com_vel = v * h + w * rp.chassis_com_x * np.array([-h[1], h[0]])
            c.resetBaseVelocity(body, [com_vel[0], com_vel[1], 0.0], [0.0, 0.0, w])
        self._com_offset = np.array([rp.chassis_com_x, 0.0, 0.0])

        self._grasp_intact = True
        self._grasp_force = np.zeros((n, 3))
        self._constraints = []
        self._object = None
        if cfg.carry_object:
            self._build_object()
        self._build_obstacles()
        self._clip_count = np.zeros(n)
        self._singular = np.zeros(n, dtype=bool)
        self._contact_acc = ContactAccumulator(
            n, self._ground, self._robots, self._obstacles, self._object, self._arm_links
        )
        self._contact_acc.add(c.getContactPoints())  # the start pose's contacts
        self._contacts = self._contact_acc.result()
        self._peak_grasp = np.linalg.norm(self._grasp_force, axis=1)

    def _build_object(self) -> None:
        c, cfg, rp, pl = self._client, self.config, self.config.robot, self.placement
        n = self.n_robots
        obj = cfg.obj
        he = obj.box_half_extents
        # the grasp pivots lie in the object's mid-plane, at the EEs' height, so that with two
        # robots the object's centre of mass is on the grasp axis (no inverted pendulum)
        z_obj = rp.arm_height
        box = [he[0], he[1], obj.thickness / 2]
        col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=box)
        vis = c.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=box, rgbaColor=[0.95, 0.8, 0.2, 0.9]
        )
        yaw = pl.object_pose[2]
        cy, sy = math.cos(yaw), math.sin(yaw)
        bc_ = obj.box_center
        com = pl.object_pose[:2] + np.array([cy * bc_[0] - sy * bc_[1], sy * bc_[0] + cy * bc_[1]])
        self._object = c.createMultiBody(
            obj.mass,
            col,
            vis,
            basePosition=[com[0], com[1], z_obj],
            baseOrientation=c.getQuaternionFromEuler([0, 0, yaw]),
        )
        c.changeDynamics(self._object, -1, linearDamping=0.0, angularDamping=0.0)
        obj_vel = np.mean(pl.ee_vel, axis=0)
        c.resetBaseVelocity(self._object, [obj_vel[0], obj_vel[1], 0.0], [0, 0, 0])
        for body in self._robots:
            for link in range(-1, c.getNumJoints(body)):
                c.setCollisionFilterPair(self._object, body, -1, link, 0)
        for i, body in enumerate(self._robots):
            g = obj.grasp_points[i] - bc_
            cid = c.createConstraint(
                body,
                self._ee_link,
                self._object,
                -1,
                pybullet.JOINT_POINT2POINT,
                [0, 0, 0],
                [0, 0, 0],
                [g[0], g[1], 0.0],
            )
            c.changeConstraint(cid, maxForce=1e6)
            self._constraints.append(cid)
        self._grasp_force[:, 2] = -obj.mass * _GRAVITY / n

    def _build_obstacles(self) -> None:
        c = self._client
        self._obstacles = []
        for ob in self.config.obstacles:
            half = [ob.half_extents[0], ob.half_extents[1], ob.height / 2]
            ocol = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
            ovis = c.createVisualShape(
                pybullet.GEOM_BOX, halfExtents=half, rgbaColor=[0.3, 0.3, 0.3, 1]
            )
            self._obstacles.append(
                c.createMultiBody(
                    0,
                    ocol,
                    ovis,
                    basePosition=[ob.center[0], ob.center[1], ob.height / 2],
                    baseOrientation=c.getQuaternionFromEuler([0, 0, ob.yaw]),
                )
            )

    # -- stepping ------------------------------------------------------------------------
    def _bind_hot_calls(self) -> None:
        """Bind the per-substep PyBullet calls to this world's client once.

        ``BulletClient.__getattr__`` builds a new partial on every attribute access, which
        costs more than the calls themselves at 240 Hz.
        """
        cid = self._client._client
        pb = pybullet
        self._pb_base_pose = functools.partial(
            pb.getBasePositionAndOrientation, physicsClientId=cid
        )
        self._pb_joint_states = functools.partial(pb.getJointStates, physicsClientId=cid)
        self._pb_set_torques = functools.partial(pb.setJointMotorControlArray, physicsClientId=cid)
        self._pb_step = functools.partial(pb.stepSimulation, physicsClientId=cid)
        self._pb_constraint_state = functools.partial(pb.getConstraintState, physicsClientId=cid)
        self._pb_apply_force = functools.partial(pb.applyExternalForce, physicsClientId=cid)
        self._pb_contacts = functools.partial(pb.getContactPoints, physicsClientId=cid)

    def _joint_state(self):
        """Axle positions (n,2), headings (n,), arm angles (n,k), theta_dot (n,m)."""
        n, k = self.n_robots, self.model.k
        axle = np.empty((n, 2))
        heading = np.empty(n)
        arm = np.empty((n, k))
        thd = np.empty((n, 2 + k))
        ccx = self._com_offset[0]
        for i, body in enumerate(self._robots):
            pos, quat = self._pb_base_pose(body)
            yaw = _yaw(quat)
            heading[i] = yaw
            axle[i, 0] = pos[0] - ccx * math.cos(yaw)
            axle[i, 1] = pos[1] - ccx * math.sin(yaw)
            for j, st in enumerate(self._pb_joint_states(body, self._joint_ids)):
                thd[i, j] = st[1]
                if j >= 2:
                    arm[i, j - 2] = st[0]
        return axle, heading, arm, thd

    def _ee_forces(self, mode: str, u_task: np.ndarray):
        """Planar object force on each EE (n, 2) used by the decoupling layer, or None."""
        if mode == "estimate":
            return np.broadcast_to(
                -(self.config.obj.mass / self.n_robots) * u_task.mean(axis=0), (self.n_robots, 2)
            )
        if mode == "measured":
            return self._grasp_force[:, :2]
        return None

    def _advance(self, u_task: np.ndarray, u_null: np.ndarray) -> None:
        cfg = self.config
        n = self.n_robots
        dt = 1.0 / cfg.physics_hz
        mode = cfg.force_feedforward if self._constraints else "none"
        clip_count = np.zeros(n)
        singular = np.zeros(n, dtype=bool)
        t0 = self.time
        torque_mode = pybullet.TORQUE_CONTROL
        fast = self._fast
        um = [tuple(row) for row in u_task.tolist()]
        ub = [tuple(row) for row in u_null.tolist()]
        fe = self._ee_forces(mode, u_task)  # constant over the period unless measured
        fe_rows = None if fe is None else fe.tolist()
        contacts = self._contact_acc
        contacts.reset()
        peak2 = [0.0] * n  # largest squared grasp-force norm per robot over the substeps
        get_contacts = self._pb_contacts
        for sub in range(cfg.substeps):
            if mode == "measured" and sub:
                fe = self._ee_forces(mode, u_task)
                fe_rows = fe.tolist()
            if fast is not None:
                for i, body in enumerate(self._robots):
                    pos, quat = self._pb_base_pose(body)
                    qx, qy, qz, qw = quat
                    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                    # gravity in the base frame: -g * (third row of the base rotation)
                    g_base = (
                        -_GRAVITY * 2.0 * (qx * qz - qw * qy),
                        -_GRAVITY * 2.0 * (qy * qz + qw * qx),
                    )
                    right, left, joint1, joint2 = self._pb_joint_states(body, self._joint_ids)
                    wr, wl = right[1], left[1]
                    q1, q1d = joint1[0], joint1[1]
                    q2, q2d = joint2[0], joint2[1]
                    tau, clipped, sing = fast.torques(
                        math.cos(yaw),
                        math.sin(yaw),
                        q1,
                        q2,
                        wr,
                        wl,
                        q1d,
                        q2d,
                        um[i],
                        ub[i],
                        None if fe_rows is None else fe_rows[i],
                        g_base,
                    )
                    clip_count[i] += clipped
                    singular[i] |= sing
                    self._pb_set_torques(body, self._joint_ids, torque_mode, forces=tau)
            else:
                axle, heading, arm, thd = self._joint_state()
                kin = self.model.kinematics(axle, heading, arm, thd)
                tau, clipped, sing = self.model.decoupling_torques(
                    kin, thd, u_task, u_null, fe, self._gravity_in_plane(heading)
                )
                clip_count += clipped
                singular |= sing
                for i, body in enumerate(self._robots):
                    self._pb_set_torques(body, self._joint_ids, torque_mode, forces=tau[i].tolist())
            if cfg.disturbance is not None:
                w = cfg.disturbance.value(t0 + sub * dt)
                if w[0] != 0.0 or w[1] != 0.0:
                    com = self._pb_base_pose(self._object)[0]
                    f = cfg.obj.mass * w
                    self._pb_apply_force(
                        self._object, -1, [f[0], f[1], 0.0], com, pybullet.WORLD_FRAME
                    )
            self._pb_step()
            contacts.add(get_contacts())
            if self._constraints:
                self._update_grasp(peak2)
        self._clip_count = clip_count / cfg.substeps
        self._singular = singular
        self._contacts = contacts.result()
        self._peak_grasp = np.sqrt(peak2)

    def _gravity_in_plane(self, heading: np.ndarray) -> np.ndarray:
        """Gravity's component in each base's plane, world axes (n, 2), m/s^2."""
        out = np.empty((self.n_robots, 2))
        for i, body in enumerate(self._robots):
            qx, qy, qz, qw = self._pb_base_pose(body)[1]
            gx, gy = -_GRAVITY * 2.0 * (qx * qz - qw * qy), -_GRAVITY * 2.0 * (qy * qz + qw * qx)
            c, s = math.cos(heading[i]), math.sin(heading[i])
            out[i] = (c * gx - s * gy, s * gx + c * gy)
        return out

    def _update_grasp(self, peak2: list) -> None:
        """Read the grasp forces after a substep, raise ``peak2`` (n squared norms, N^2) to
        them, and release every grasp if one exceeds the limit."""
        limit2 = self.config.grasp_force_limit**2
        broken = False
        for i, cid in enumerate(self._constraints):
            # getConstraintState: force the constraint applies to its child (the object);
            # the object pushes back on the EE with the opposite force
            fx, fy, fz = self._pb_constraint_state(cid)[:3]
            self._grasp_force[i] = (-fx, -fy, -fz)
            f2 = fx * fx + fy * fy + fz * fz
            if f2 > peak2[i]:
                peak2[i] = f2
            broken |= f2 > limit2
        if broken:
            for cid in self._constraints:
                self._client.removeConstraint(cid)
            self._constraints = []
            self._grasp_intact = False
            self._grasp_force = np.zeros_like(self._grasp_force)

    # -- read-out -------------------------------------------------------------------------
    def state(self) -> TeamState:
        c, rp = self._client, self.config.robot
        n = self.n_robots
        axle, heading, arm, thd = self._joint_state()
        ee_pos = np.empty((n, 2))
        ee_vel = np.empty((n, 2))
        base_pos = np.empty((n, 2))
        base_vel = np.empty((n, 2))
        yaw_rate = np.empty(n)
        slip = np.empty(n)
        for i, body in enumerate(self._robots):
            ls = c.getLinkState(body, self._ee_link, computeLinkVelocity=1)
            ee_pos[i] = ls[0][:2]
            ee_vel[i] = ls[6][:2]
            com, _ = c.getBasePositionAndOrientation(body)
            v_com, w_com = c.getBaseVelocity(body)
            wz = w_com[2]
            yaw_rate[i] = wz
            h = np.array([math.cos(heading[i]), math.sin(heading[i])])
            nrm = np.array([-h[1], h[0]])
            com2 = np.array(com[:2])
            base_pos[i] = axle[i] + rp.lookahead * h
            r_b = base_pos[i] - com2
            base_vel[i] = np.array(v_com[:2]) + wz * np.array([-r_b[1], r_b[0]])
            r_a = axle[i] - com2
            v_axle = np.array(v_com[:2]) + wz * np.array([-r_a[1], r_a[0]])
            slip[i] = float(v_axle @ nrm)
        if self._object is not None:
            com, quat = c.getBasePositionAndOrientation(self._object)
            v_o, w_o = c.getBaseVelocity(self._object)
            yaw = _yaw(quat)
            bc_ = self.config.obj.box_center
            off = -np.array(
                [
                    math.cos(yaw) * bc_[0] - math.sin(yaw) * bc_[1],
                    math.sin(yaw) * bc_[0] + math.cos(yaw) * bc_[1],
                ]
            )
            origin = np.array(com[:2]) + off
            v_origin = np.array(v_o[:2]) + w_o[2] * np.array([-off[1], off[0]])
            object_pose = np.array([origin[0], origin[1], yaw])
            object_vel = np.array([v_origin[0], v_origin[1], w_o[2]])
        else:  # no physical object: the rigid fit of the grasp points to the EEs
            object_pose = fit_rigid_2d(self.config.obj.grasp_points, ee_pos)
            object_vel = rigid_velocity_2d(object_pose, self.config.obj.grasp_points, ee_vel)
        planar = self._grasp_force[:, :2]
        internal = planar - planar.mean(axis=0) if self._constraints else np.zeros((n, 2))
        return TeamState(
            time=self.time,
            ee_pos=ee_pos,
            ee_vel=ee_vel,
            base_pos=base_pos,
            base_vel=base_vel,
            heading=heading,
            yaw_rate=yaw_rate,
            axle_pos=axle,
            lateral_slip=slip,
            arm_angles=arm,
            joint_vel=thd,
            object_pose=object_pose,
            object_vel=object_vel,
            grasp_force=self._grasp_force,
            internal_force=internal,
            grasp_intact=self._grasp_intact,
            contacts=self._contacts,
            torque_clipped=self._clip_count,
            singular=self._singular,
            peak_grasp_force=self._peak_grasp,
        )

    @property
    def client(self):
        """The world's BulletClient (for rendering and debugging; policies never see it)."""
        return self._client

    def close(self) -> None:
        if self._client is not None:
            try:
                self._client.disconnect()
            except pybullet.error:
                pass
            self._client = None
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None
        super().close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

