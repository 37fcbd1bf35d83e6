"""The ray caster of the synthetic LiDAR: one :class:`~topmos.data.scan.Scan` per sweep of a
:class:`SimWorld`, with per-point class, instance, MOS label and ego mask, and the boxes of every
object (the entry points are in :mod:`topmos.data.simulator.simulate`).

Per sweep: agents are placed at their pose at the sweep's timestamp (points are therefore
motion-compensated to the scan time, as both datasets deliver them); every ray of the
elevation x azimuth grid is cast from the sensor origin against the ground height field, the
static and dynamic primitives (broad phase by azimuth/elevation window) and the ego body; the
nearest hit wins (occlusion). Then range noise, random drop-out, min/max range and a weak-return
cut for dark far surfaces are applied.

Intensity: the surface's reflectivity (per material class; painted road markings brighter) x a
per-return texture factor x a range falloff x an incidence factor
``INCIDENCE_FLOOR + (1 - INCIDENCE_FLOOR) |cos theta|`` (theta between the beam and the surface
normal: box faces, cylinder sides and caps, the sloped ground plane; curb faces count as level
ground, the ego body as facing the sensor). The incidence factor draws no random numbers and does
not enter the weak-return cut, so point positions are independent of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topmos.data.classes import EGO_THRESHOLDS, MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, Cls
from topmos.data.scan import Boxes, Scan
from topmos.data.sensors import SensorConfig
from topmos.data.simulator.agents import PART_BOX, PART_CYL, Agents, ego_trajectory, generate_agents
from topmos.data.simulator.world import (
    REFLECTIVITY,
    Ground,
    StaticScene,
    WorldConfig,
    generate_static,
)
from topmos.geometry.raycast import (
    box_corners,
    box_normals,
    cylinder_corners,
    cylinder_normals,
    grid_candidates,
    nearest_hits,
    ray_box_pairs,
    ray_cylinder_pairs,
)

#: reflectivity of painted lane markings
MARKING_REFLECTIVITY = 0.75
#: share of a surface's intensity left at grazing incidence (Lambertian ``|cos theta|`` above it)
INCIDENCE_FLOOR = 0.2
#: returns whose reflectivity x (1 - (r / max_range)^2) falls below this are lost (weak echo)
WEAK_RETURN = 0.012


def ego_mos_state(speed: float) -> int:
    """MOS state of ego-body points from the ego speed (m/s), :data:`EGO_THRESHOLDS`."""
    lo, hi = EGO_THRESHOLDS
    if speed < lo:
        return MOS_STATIC
    if speed > hi:
        return MOS_MOVING
    return MOS_UNKNOWN


@dataclass
class SimWorld:
    """Everything about one simulated sequence that does not change between sweeps."""

    sensor: SensorConfig
    cfg: WorldConfig
    seed: int
    t_grid: np.ndarray
    ego_x: np.ndarray
    ego_speed: np.ndarray
    ego_lane_y: float
    ground: Ground
    static: StaticScene
    agents: Agents

    def ego_state(self, time: float) -> tuple[np.ndarray, float]:
        """(4, 4) vehicle -> world pose and ego speed (m/s) at ``time``."""
        x = float(np.interp(time, self.t_grid, self.ego_x))
        v = float(np.interp(time, self.t_grid, self.ego_speed))
        pitch = np.arctan(self.ground.slope)
        T = np.eye(4)
        c, s = np.cos(pitch), np.sin(pitch)
        T[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]  # nose up on an uphill slope
        T[:3, 3] = [x, self.ego_lane_y, self.ground.slope * x]
        return T, v


def build_world(sensor: SensorConfig, n_scans: int, seed: int, cfg: WorldConfig) -> SimWorld:
    """Generate the street, the agents and the ego trajectory for ``n_scans`` sweeps."""
    rng = np.random.default_rng([seed, 0])
    duration = (n_scans - 1) * sensor.scan_period
    dt = min(0.02, sensor.scan_period / 2)
    n_pre = int(np.ceil(sensor.scan_period / dt)) + 1  # rolling shutter reaches before t = 0
    t_grid = (np.arange(int(np.ceil(duration / dt)) + 2 + 2 * n_pre) - n_pre) * dt
    lane_y = -0.5 * cfg.lane_width
    slope = float(rng.uniform(-cfg.max_slope, cfg.max_slope))
    ego_x, ego_v = ego_trajectory(cfg, rng, t_grid, lane_y)
    margin = min(sensor.max_range, 100.0) + 10.0
    x_min, x_max = float(ego_x.min()) - margin, float(ego_x.max()) + margin
    cross = []
    xc = x_min + rng.uniform(10.0, max(cfg.cross_street_spacing, 10.0))
    while cfg.cross_street_spacing > 0 and xc < x_max:
        cross.append(xc)
        xc += cfg.cross_street_spacing * rng.uniform(0.8, 1.2)
    ground = Ground(cfg, slope, np.array(cross))
    static = generate_static(cfg, rng, x_min, x_max, ground)
    agents = generate_agents(cfg, rng, t_grid, x_min, x_max, ground, lane_y)
    return SimWorld(sensor, cfg, seed, t_grid, ego_x, ego_v, lane_y, ground, static, agents)


class Caster:
    """Ray casting of one sensor against one world (holds per-sequence caches)."""

    def __init__(self, w: SimWorld):
        self.w = w
        s = w.sensor
        self.el = s.elevations_sorted_rad()
        self.n_b, self.n_c = len(self.el), s.azimuth_steps
        self.dirs_s = s.ray_directions()  # (R, 3) sensor frame
        self.T_vs = s.sensor_to_vehicle()
        st = w.static
        self.st_box_corners = box_corners(st.box_center, st.box_half, st.box_yaw)
        self.st_cyl_corners = cylinder_corners(st.cyl_xy, st.cyl_radius, st.cyl_z0, st.cyl_z1)
        self.st_box_reach = np.linalg.norm(st.box_half[:, :2], axis=1)
        self.st_cyl_reach = st.cyl_radius
        self.t_ego = self._cast_ego_body()
        rng = np.random.default_rng([w.seed, 2])
        lo, hi = REFLECTIVITY[Cls.EGO]
        self.ego_refl = float(rng.uniform(lo, hi))

    def _cast_ego_body(self) -> np.ndarray:
        """(R,) range of every ray to the ego body (inf: misses); identical for all sweeps."""
        cx, length, width, top = self.w.sensor.ego_body
        center = np.array([[cx, 0.0, (top + 0.3) / 2]])
        half = np.array([[length / 2, width / 2, (top - 0.3) / 2]])
        corners_v = box_corners(center, half, np.zeros(1))
        R, o = self.T_vs[:3, :3], self.T_vs[:3, 3]
        corners_s = (corners_v - o) @ R  # vehicle -> sensor
        ray, prim = grid_candidates(corners_s, self.el, self.n_c)
        t = ray_box_pairs(o, self.dirs_s[ray] @ R.T, center[prim], half[prim], np.zeros(len(ray)))
        out = np.full(len(self.dirs_s), np.inf)
        np.minimum.at(out, ray, t)
        return out

    def scan(self, index: int, time: float, name: str) -> Scan:
        w, s = self.w, self.w.sensor
        T_wv, ego_v = w.ego_state(time)
        pose = T_wv @ self.T_vs
        R, o = pose[:3, :3], pose[:3, 3]
        dirs_w = self.dirs_s @ R.T
        reach = s.max_range + 1.0

        # --- primitives of this sweep: static ones in range + the agents' parts ---
        st = w.static
        ag = w.agents
        state = ag.state(time, w.ground)  # labels and boxes: the pose at the scan timestamp
        pa = ag.part_agent
        px, py, _, _, _ = self._parts(state)
        sb = (
            np.hypot(st.box_center[:, 0] - o[0], st.box_center[:, 1] - o[1]) - self.st_box_reach
            < reach
        )
        sc = np.hypot(st.cyl_xy[:, 0] - o[0], st.cyl_xy[:, 1] - o[1]) - self.st_cyl_reach < reach
        near = np.hypot(px - o[0], py - o[1]) < reach + 6.0
        ab = near & (ag.part_kind == PART_BOX)
        ac = near & (ag.part_kind == PART_CYL)
        # rolling shutter: column c fires at time + ((c + 0.5) / W - 0.5) * period; agents are
        # placed at the mid-time of each of S azimuth sectors and cast only in that sector, so
        # moving objects are skewed by their own motion while static structure is not
        n_sec = max(1, s.time_skew_sectors)
        bounds = (np.arange(n_sec + 1) * self.n_c) // n_sec
        sec_b, sec_c = [], []
        for k in range(n_sec):
            tk = time + ((k + 0.5) / n_sec - 0.5) * s.scan_period if n_sec > 1 else time
            sk = ag.state(tk, w.ground) if n_sec > 1 else state
            qx, qy, qz0, qz1, qyaw = self._parts(sk)
            sec_b.append((qx[ab], qy[ab], qz0[ab], qz1[ab], qyaw[ab]))
            sec_c.append((qx[ac], qy[ac], qz0[ac], qz1[ac]))
        bx, by, bz0, bz1, byaw = (np.concatenate(v) for v in zip(*sec_b, strict=True))
        cx, cyy, cz0, cz1 = (np.concatenate(v) for v in zip(*sec_c, strict=True))
        pab = np.tile(pa[ab], n_sec)
        pac = np.tile(pa[ac], n_sec)
        win_b = np.repeat(np.stack([bounds[:-1], bounds[1:]], 1), int(ab.sum()), axis=0)
        win_c = np.repeat(np.stack([bounds[:-1], bounds[1:]], 1), int(ac.sum()), axis=0)
        n_sb, n_sc = int(sb.sum()), int(sc.sum())
        full_b = np.tile([0, self.n_c], (n_sb, 1))
        full_c = np.tile([0, self.n_c], (n_sc, 1))

        b_center = np.concatenate([st.box_center[sb], np.column_stack([bx, by, (bz0 + bz1) / 2])])
        b_half = np.concatenate(
            [
                st.box_half[sb],
                np.column_stack(
                    [ag.part_half[np.tile(np.flatnonzero(ab), n_sec)], (bz1 - bz0) / 2]
                ),
            ]
        )
        b_yaw = np.concatenate([st.box_yaw[sb], byaw])
        c_xy = np.concatenate([st.cyl_xy[sc], np.column_stack([cx, cyy])])
        c_r = np.concatenate(
            [st.cyl_radius[sc], ag.part_half[np.tile(np.flatnonzero(ac), n_sec), 0]]
        )
        c_z0 = np.concatenate([st.cyl_z0[sc], cz0])
        c_z1 = np.concatenate([st.cyl_z1[sc], cz1])

        # per-primitive labels: static stuff has instance 0 and is static
        agent_of = np.concatenate([np.full(n_sb, -1), pab, np.full(n_sc, -1), pac])
        is_agent = agent_of >= 0
        ai = np.where(is_agent, agent_of, 0)
        lab_cls = np.concatenate([st.box_cls[sb], ag.cls[pab], st.cyl_cls[sc], ag.cls[pac]])
        lab_refl = np.concatenate([st.box_refl[sb], ag.refl[pab], st.cyl_refl[sc], ag.refl[pac]])
        lab_inst = np.where(is_agent, ag.instance[ai] if len(ag) else 0, 0).astype(np.int32)
        lab_mos = np.where(is_agent, state.mos[ai] if len(ag) else 0, MOS_STATIC).astype(np.int8)

        # --- broad phase in the sensor frame, exact tests in the world frame ---
        corners_b = np.concatenate(
            [self.st_box_corners[sb], box_corners(b_center[n_sb:], b_half[n_sb:], b_yaw[n_sb:])]
        )
        corners_c = np.concatenate(
            [
                self.st_cyl_corners[sc],
                cylinder_corners(c_xy[n_sc:], c_r[n_sc:], c_z0[n_sc:], c_z1[n_sc:]),
            ]
        )
        rb, kbx = grid_candidates(
            (corners_b - o) @ R, self.el, self.n_c, col_window=np.concatenate([full_b, win_b])
        )
        rc, kcy = grid_candidates(
            (corners_c - o) @ R, self.el, self.n_c, col_window=np.concatenate([full_c, win_c])
        )
        tb = ray_box_pairs(o, dirs_w[rb], b_center[kbx], b_half[kbx], b_yaw[kbx])
        tc = ray_cylinder_pairs(o, dirs_w[rc], c_xy[kcy], c_r[kcy], c_z0[kcy], c_z1[kcy])
        n_rays = len(self.dirs_s)
        p_ray = np.concatenate([rb, rc])
        p_t = np.concatenate([tb, tc])
        p_k = np.concatenate([kbx, kcy + len(b_center)])
        if w.cfg.vegetation_porosity > 0:
            # foliage is porous: a share of the beams passes through crowns and hedges
            veg = lab_cls[p_k] == Cls.VEGETATION
            rng_veg = np.random.default_rng([w.seed, 3, index])
            gone = veg & (rng_veg.random(len(p_k)) < w.cfg.vegetation_porosity)
            p_t = np.where(gone, np.inf, p_t)
        t_obj, k_obj = nearest_hits(p_ray, p_t, p_k, n_rays)
        t_gnd, cls_gnd = w.ground.cast(o, dirs_w)

        # --- nearest of objects / ground / ego body ---
        t = np.minimum(np.minimum(t_obj, t_gnd), self.t_ego)
        hit = np.isfinite(t)
        from_ego = hit & (self.t_ego == t)
        from_obj = hit & ~from_ego & (t_obj == t)
        from_gnd = hit & ~from_ego & ~from_obj

        # map global primitive index (boxes then cylinders) to label rows (boxes: static, agent;
        # cylinders: static, agent) -- the label arrays are laid out in the same order
        cls = np.full(n_rays, Cls.UNLABELED, dtype=np.int16)
        inst = np.zeros(n_rays, dtype=np.int32)
        mos = np.zeros(n_rays, dtype=np.int8)
        refl = np.zeros(n_rays)
        k = k_obj[from_obj]
        cls[from_obj] = lab_cls[k]
        inst[from_obj] = lab_inst[k]
        mos[from_obj] = lab_mos[k]
        refl[from_obj] = lab_refl[k]
        cls[from_gnd] = cls_gnd[from_gnd]
        hp = o + dirs_w[from_gnd] * t[from_gnd, None]
        g_refl = np.array([np.mean(REFLECTIVITY.get(c, (0.2, 0.2))) for c in range(len(Cls))])
        refl[from_gnd] = g_refl[cls_gnd[from_gnd]]
        prim = np.where(from_obj, k_obj, -1)  # the primitive each object return comes from
        mark = (cls_gnd[from_gnd] == Cls.ROAD) & w.ground.marking(hp[:, 0], hp[:, 1])
        refl[np.flatnonzero(from_gnd)[mark]] = MARKING_REFLECTIVITY
        cls[from_ego] = Cls.EGO
        mos[from_ego] = ego_mos_state(ego_v)
        refl[from_ego] = self.ego_refl

        # --- beam divergence: mixed returns at depth edges ---
        if s.beam_divergence > 0:
            mixed = self._mixed_pixels(
                index, t, from_obj & ~from_ego, hit & ~from_ego, k_obj, o, R,
                (b_center, b_half, b_yaw), (c_xy, c_r, c_z0, c_z1), lab_inst,
            )  # fmt: skip
            for ray_i, k_near, t_new, near in mixed:
                t[ray_i] = t_new
                cls[ray_i[near]] = lab_cls[k_near[near]]
                inst[ray_i[near]] = lab_inst[k_near[near]]
                mos[ray_i[near]] = lab_mos[k_near[near]]
                refl[ray_i[near]] = lab_refl[k_near[near]]
                prim[ray_i[near]] = k_near[near]

        # --- sensor effects ---
        rng = np.random.default_rng([w.seed, 1, index])
        r = t + rng.normal(0.0, s.range_noise, n_rays)
        keep = hit & (r >= s.min_range) & (r <= s.max_range)
        keep &= rng.random(n_rays) >= s.dropout
        with np.errstate(invalid="ignore"):
            falloff = 1.0 - np.minimum(r / s.max_range, 1.0) ** 2
        keep &= refl * falloff >= WEAK_RETURN
        idx = np.flatnonzero(keep)
        texture = np.exp(rng.normal(0.0, 0.15, n_rays))
        incidence = self._incidence(
            idx, dirs_w, t, prim, from_ego, (b_center, b_half, b_yaw), (c_xy, c_r, c_z0, c_z1), o
        )
        shade = (refl * texture * (0.6 + 0.4 * falloff))[idx] * incidence
        inten = np.clip(shade, 0.0, 1.0) * s.intensity_scale
        points = (self.dirs_s[idx] * r[idx, None]).astype(np.float32)

        boxes = self._boxes(state, o, pose, reach)
        return Scan(
            points=points,
            intensity=inten.astype(np.float32),
            timestamp=float(time),
            pose=pose,
            semantic=cls[idx],
            instance=inst[idx],
            mos=mos[idx],
            ego_mask=from_ego[idx],
            boxes=boxes,
            name=name,
            extras={"ring": (idx % self.n_b).astype(np.int16)},
        )

    def _incidence(
        self,
        idx: np.ndarray,
        dirs_w: np.ndarray,
        t: np.ndarray,
        prim: np.ndarray,
        from_ego: np.ndarray,
        boxes: tuple[np.ndarray, ...],
        cyls: tuple[np.ndarray, ...],
        o: np.ndarray,
    ) -> np.ndarray:
        """(len(idx),) ``INCIDENCE_FLOOR + (1 - INCIDENCE_FLOOR) |cos theta|`` of the kept rays
        ``idx`` (world directions ``dirs_w``, noiseless ranges ``t``, primitive ``prim``: box
        rows, then cylinder rows, -1 ground or ego body; ``from_ego`` (R,) the ego body's returns)."""
        b_center, b_half, b_yaw = boxes
        c_xy, c_r, c_z0, c_z1 = cyls
        nbox = len(b_center)
        d = dirs_w[idx]
        k = prim[idx]
        hp = o + d * t[idx, None]
        normal = np.zeros_like(d)
        slope = self.w.ground.slope
        normal[:] = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)  # ground plane
        isb = (k >= 0) & (k < nbox)
        kb = k[isb]
        normal[isb] = box_normals(hp[isb], b_center[kb], b_half[kb], b_yaw[kb])
        isc = k >= nbox
        kc = k[isc] - nbox
        normal[isc] = cylinder_normals(hp[isc], c_xy[kc], c_r[kc], c_z0[kc], c_z1[kc])
        cos = np.abs(np.sum(normal * d, axis=1))
        cos[from_ego[idx]] = 1.0  # the ego body's shape is not modelled for shading
        return INCIDENCE_FLOOR + (1.0 - INCIDENCE_FLOOR) * cos

    def _mixed_pixels(
        self,
        index: int,
        t: np.ndarray,
        from_obj: np.ndarray,
        hit: np.ndarray,
        k_obj: np.ndarray,
        o: np.ndarray,
        R: np.ndarray,
        boxes: tuple[np.ndarray, ...],
        cyls: tuple[np.ndarray, ...],
        lab_inst: np.ndarray,
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Returns whose footprint (half-angle ``beam_divergence / 2``) straddles a depth edge.

        A ray whose azimuth neighbour hit a nearer object (by > 0.3 m) is re-cast at half the
        divergence towards it against that object; if the footprint touches it, with
        probability 1/2 the sensor reports it: the nearer range (and the object's labels) for a
        jump of >= 1 m or a different object, otherwise a range in between (edge "ghosts" on
        one surface). Returns (rays, nearer primitive, new range, took-nearer-labels) per
        neighbour side; the rays of the two sides are disjoint.
        """
        n_c, n_b = self.n_c, self.n_b
        half_div = self.w.sensor.beam_divergence / 2
        b_center, b_half, b_yaw = boxes
        c_xy, c_r, c_z0, c_z1 = cyls
        nbox = len(b_center)
        rng = np.random.default_rng([self.w.seed, 4, index])
        el = self.el
        az = self.w.sensor.azimuths_rad()
        cols = np.arange(n_c)[:, None]
        beams = np.arange(n_b)[None, :]
        done = np.zeros(len(t), dtype=bool)
        out = []
        for shift in (1, -1):
            nb = (((cols - shift) % n_c) * n_b + beams).ravel()  # neighbour at column c - shift
            cand = np.flatnonzero(hit & from_obj[nb] & (t[nb] < t - 0.3) & ~done)
            if len(cand) == 0:
                continue
            j = nb[cand]
            k = k_obj[j]
            e = el[cand % n_b]
            a = az[cand // n_b] - shift * half_div / np.cos(e)
            d_s = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], 1)
            d_w = d_s @ R.T
            t_off = np.full(len(cand), np.inf)
            isb = k < nbox
            kb = k[isb]
            t_off[isb] = ray_box_pairs(o, d_w[isb], b_center[kb], b_half[kb], b_yaw[kb])
            kc = k[~isb] - nbox
            t_off[~isb] = ray_cylinder_pairs(o, d_w[~isb], c_xy[kc], c_r[kc], c_z0[kc], c_z1[kc])
            ok = np.isfinite(t_off) & (t_off < t[cand]) & (rng.random(len(cand)) < 0.5)
            cand, k, t_off = cand[ok], k[ok], t_off[ok]
            far_k = np.where(from_obj[cand], k_obj[cand], -1)
            same = (far_k >= 0) & (lab_inst[np.maximum(far_k, 0)] == lab_inst[k])
            same |= (far_k < 0) & (lab_inst[k] == 0)  # both static stuff (ground behind a pole)
            blend = same & (t[cand] - t_off < 1.0)
            t_new = np.where(blend, t_off + rng.random(len(cand)) * (t[cand] - t_off), t_off)
            done[cand] = True
            out.append((cand, k, t_new, ~blend))
        return out

    def _parts(self, state) -> tuple[np.ndarray, ...]:
        """World x, y, z0, z1, yaw (P,) of every agent part for one agent state."""
        ag = self.w.agents
        pa = ag.part_agent
        c, sn = np.cos(state.yaw[pa]), np.sin(state.yaw[pa])
        px = state.x[pa] + c * ag.part_off[:, 0] - sn * ag.part_off[:, 1]
        py = state.y[pa] + sn * ag.part_off[:, 0] + c * ag.part_off[:, 1]
        return px, py, state.z[pa] + ag.part_z[:, 0], state.z[pa] + ag.part_z[:, 1], state.yaw[pa]

    def _boxes(self, state, o: np.ndarray, pose: np.ndarray, reach: float) -> Boxes:
        ag = self.w.agents
        if len(ag) == 0:
            return Boxes.empty()
        near = np.hypot(state.x - o[0], state.y - o[1]) < reach
        world = Boxes(
            center=np.column_stack([state.x, state.y, state.z + ag.size[:, 2] / 2])[near],
            size=ag.size[near].copy(),
            yaw=state.yaw[near].copy(),
            velocity=state.velocity[near],
            cls=ag.cls[near].copy(),
            instance=ag.instance[near].copy(),
            moving=state.mos[near].copy(),
        )
        return world.transformed(np.linalg.inv(pose))
