"""Physical vehicle simulator with ground truth, written independently of the estimator.

Nothing here uses the load-transfer equations of ``rt.estimation``: strut and tyre
forces come out of integrated multibody dynamics, so scoring the estimator against
this simulator tests the HFLTM as a model, not just the filter.

Model (ISO 8855 axes, SI units, small body angles):

* planar motion of the whole vehicle (vx, vy, yaw rate) with a saturating tyre
  model per wheel (``mu Fz sin(C atan(B alpha))``, cornering stiffness proportional
  to load) and a friction-ellipse cap on drive/brake forces;
* sprung body: heave, roll, pitch;
* per axle either a beam axle (heave and roll, carrying both wheels) or independent
  wheels (each wheel carrier its own vertical degree of freedom); tyres with
  vertical stiffness and damping that can lift (``Fz >= 0``);
* per corner a strut (spring, damper, Coulomb friction with a compression/rebound
  asymmetry, bump stop) between body and axle at the spring track (at the wheel for
  independent wheels); an anti-roll bar per axle acting on the left-right travel
  difference beside the struts;
* linkages: lateral forces reach the body through a Panhard rod (front beam axle,
  inclined, so that the transfer differs between left and right turns), an A-frame
  (rear beam axle) or, for independent wheels, links whose lines of action pass
  through the roll centre (each carries half the axle's lateral force and pushes
  its wheel down or up by ``F h_rc / (B/2)``; the links carry the wheel carrier's
  own lateral inertia); longitudinal forces through arms at the pitch-centre
  heights, inclined for anti-dive and anti-squat;
* aerodynamic drag at its own height, rolling resistance, road grade and bank, and
  road roughness under each wheel track.

Sensors read what real transducers would: the strut pressure transducer sees spring
and damper but not friction or the bump stop; accelerometers read specific force on
the body at each strut top, on each wheel carrier and at an IMU offset from the CG.
Integration: semi-implicit Euler at 1 kHz (tyre mode about 7 Hz, so omega dt ~ 0.05).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .maneuvers import Maneuver
from .vehicle import G, Vehicle

CORNERS = ("fl", "fr", "rl", "rr")


@dataclass
class SimResult:
    columns: dict[str, np.ndarray]
    sidecar: dict
    lift_times_s: dict[str, float | None]
    stopped_early: bool


def simulate(vehicle: Vehicle, maneuver: Maneuver, seed: int = 0, dt_s: float = 0.001,
             progress: Callable[[float], None] | None = None) -> SimResult:
    v = vehicle
    sp = v.suspension
    rng = np.random.default_rng(seed)
    L, B, s_tr = v.wheelbase_m, v.track_m, sp.spring_track_m
    a, b = v.a_m, v.b_m
    ms = v.sprung_mass_kg
    mu_ax = (v.unsprung_mass_kg[0] + v.unsprung_mass_kg[1], v.unsprung_mass_kg[2] + v.unsprung_mass_kg[3])
    M = v.total_mass_kg
    hcg, hw = v.cg_height_m, v.wheel_radius_m
    y_cg = B / 2.0 - v.l_m                        # CG left of the centreline (ISO y)
    indep = (v.front_independent, v.rear_independent)
    k_arb = (v.arb_front_Npm, v.arb_rear_Npm)
    s_ax = tuple(B if indep[j] else s_tr for j in range(2))   # strut spacing per axle
    # strut positions relative to the sprung CG (x forward, y left)
    xs = (a, a, -b, -b)
    ys = (s_ax[0] / 2 - y_cg, -s_ax[0] / 2 - y_cg, s_ax[1] / 2 - y_cg, -s_ax[1] / 2 - y_cg)
    side = (1.0, -1.0, 1.0, -1.0)                 # left +, right - on the axle
    ax_of = (0, 0, 1, 1)
    k_spring = (sp.spring_front_Npm,) * 2 + (sp.spring_rear_Npm,) * 2
    c_damp = (sp.damper_front_Nspm,) * 2 + (sp.damper_rear_Nspm,) * 2
    # static strut loads (preloads at static ride height) and tyre loads
    Ft0 = [0.0] * 4
    share_l = [(s_ax[j] / 2 + y_cg) / s_ax[j] for j in range(2)]
    F0 = [ms * G * b / L * share_l[0], ms * G * b / L * (1 - share_l[0]),
          ms * G * a / L * share_l[1], ms * G * a / L * (1 - share_l[1])]
    for j, (il, ir) in enumerate(((0, 1), (2, 3))):
        if indep[j]:
            Ft0[il] = F0[il] + v.unsprung_mass_kg[il] * G
            Ft0[ir] = F0[ir] + v.unsprung_mass_kg[ir] * G
            continue
        tot = F0[il] + F0[ir] + mu_ax[j] * G
        diff = (s_ax[j] / B) * (F0[il] - F0[ir])
        Ft0[il], Ft0[ir] = (tot + diff) / 2, (tot - diff) / 2
    # tyre model
    C = v.tyre_shape_c
    Bt = v.tyre_cornering_per_rad / (C * v.tyre_mu)
    mu = v.tyre_mu
    # linkage geometry
    hrc = (v.roll_centre_front_m, v.roll_centre_rear_m)
    hpc = (v.pitch_centre_front_m, v.pitch_centre_rear_m)
    tan_pan = math.tan(v.panhard_angle_rad)
    y_pan_body = -0.45 - y_cg                     # rod's body mount: right side of the front
    y_pan_axle = 0.45                             # rod's axle end: left side
    tan_ad, tan_as = math.tan(v.anti_dive_rad), math.tan(v.anti_squat_rad)
    Izs = v.yaw_inertia_kgm2 * ms / M
    h_ra = 0.5 * (hrc[0] + hrc[1])
    # sensors
    sn = v.sensors
    bias_body = rng.normal(0, sn.accel_bias_mps2, 4)
    bias_unspr = rng.normal(0, sn.accel_bias_mps2, 4)
    bias_imu = rng.normal(0, sn.imu_bias_mps2, 3)
    rx, ry, rz = sn.imu_offset_m
    every = max(1, int(round(1.0 / (sn.rate_hz * dt_s))))

    n = int(round(maneuver.duration_s / dt_s))
    names = (["t_s"] + [f"strut_force_{c}_N" for c in CORNERS] + [f"strut_disp_{c}_m" for c in CORNERS]
             + [f"az_body_{c}_mps2" for c in CORNERS] + [f"az_unsprung_{c}_mps2" for c in CORNERS]
             + ["ax_mps2", "ay_mps2", "az_mps2", "roll_rate_radps", "pitch_rate_radps", "yaw_rate_radps",
                "speed_mps", "steer_rad"]
             + [f"true_tire_fz_{c}_N" for c in CORNERS]
             + ["true_roll_rad", "true_pitch_rad", "true_ax_mps2", "true_ay_mps2", "true_sprung_mass_kg"]
             + [f"true_strut_friction_{c}_N" for c in CORNERS])
    out = {k: np.full(n, np.nan) for k in names}

    # state
    X = Y = psi = 0.0
    vx = maneuver.initial_speed_mps
    vy = r = 0.0
    s = 0.0
    e_y = e_psi = 0.0
    z = zd = phi = phid = th = thd = 0.0
    za = [0.0, 0.0]
    zad = [0.0, 0.0]
    pa = [0.0, 0.0]
    pad = [0.0, 0.0]
    zu = [0.0] * 4                                # independent wheel carriers: vertical position, rate
    zud = [0.0] * 4
    zudd = [0.0] * 4
    Fj = [0.0] * 4                                # link (jacking) force on the body, independent wheels
    prev_road = [0.0] * 4
    lift = {c: None for c in CORNERS}
    first_lift_t = None
    stopped_early = False
    ms_now = ms
    road = maneuver.road
    x_w = (a, a, -b, -b)
    y_w = (B / 2 - y_cg, -B / 2 - y_cg, B / 2 - y_cg, -B / 2 - y_cg)
    Fs = [0.0] * 4
    Fmeas = [0.0] * 4
    Ft = [0.0] * 4
    comp = [0.0] * 4
    fric = [0.0] * 4
    Fx = [0.0] * 4
    Fy = [0.0] * 4
    n_done = n
    for k in range(n):
        t = k * dt_s
        if progress is not None and k % 5000 == 0:
            progress(t)
        if t >= v.payload_time_s:
            ms_now = ms + v.payload_kg
        grade, bank = maneuver.grade(s), maneuver.bank(s)
        gx, gy = -G * math.sin(grade), -G * math.sin(bank)
        gn = G * math.cos(grade) * math.cos(bank)
        # --- driver ------------------------------------------------------------------
        vref = maneuver.speed_ref(t, s)
        if maneuver.steer is not None:
            delta = maneuver.steer(t, s)
        else:
            kap = maneuver.curvature(s + 0.5 * vx)               # short preview
            kus = 0.004                                           # rad per m/s^2 of ay, understeer comp
            delta = math.atan(L * kap) + kus * vx * vx * kap - 0.08 * e_y - 0.6 * e_psi \
                + 0.05 * (vx * maneuver.curvature(s) - r)
            delta = max(-0.6, min(0.6, delta))
        v_ahead = maneuver.speed_ref(t + 0.5, s + 0.5 * vx)
        a_cmd = 1.5 * (vref - vx) + (v_ahead - vref) / 0.5      # feedback + preview feed-forward
        a_cmd = max(-6.0, min(3.0, a_cmd))
        fx_total = M * a_cmd + v.rolling_resistance * M * G * (1 if vx > 0.1 else 0) \
            + 0.5 * 1.2 * v.aero_cda_m2 * vx * abs(vx) - M * gx
        if vref <= 0.0 and vx < 0.5:
            fx_total = -4000.0 * vx                               # hold at standstill
        front_share = v.brake_front_share if fx_total < 0 else v.drive_front_share
        # --- vertical: struts, tyres ---------------------------------------------------
        for i in range(4):
            j = ax_of[i]
            zb = z + ys[i] * phi - xs[i] * th
            zbd = zd + ys[i] * phid - xs[i] * thd
            if indep[j]:
                zs_ax, zs_axd = zu[i], zud[i]
            else:
                zs_ax = za[j] + side[i] * (s_tr / 2) * pa[j]
                zs_axd = zad[j] + side[i] * (s_tr / 2) * pad[j]
            c_ = zs_ax - zb
            cd = zs_axd - zbd
            comp[i] = c_
            fm = F0[i] + k_spring[i] * c_ + c_damp[i] * cd
            if fm < 0.0:
                fm = 0.0                                          # top-out: a strut cannot pull
            ff = sp.friction_N * (1.0 + (sp.friction_asym if cd > 0 else 0.0)) * math.tanh(cd / sp.friction_vel_mps)
            fb = sp.bump_rate_Npm * (c_ - sp.bump_travel_m) if c_ > sp.bump_travel_m else 0.0
            Fmeas[i] = fm
            fric[i] = ff
            Fs[i] = fm + ff + fb
            # tyre
            sw = s + x_w[i]
            hr = road.height(sw, side[i] > 0) if road is not None else 0.0
            hrd = (hr - prev_road[i]) / dt_s if k > 0 else 0.0
            prev_road[i] = hr
            if indep[j]:
                zw, zwd = zu[i], zud[i]
            else:
                zw = za[j] + side[i] * (B / 2) * pa[j]
                zwd = zad[j] + side[i] * (B / 2) * pad[j]
            ft = Ft0[i] + v.tyre_rate_Npm * (hr - zw) + v.tyre_damping_Nspm * (hrd - zwd)
            Ft[i] = ft if ft > 0.0 else 0.0
        # anti-roll bars: beside the struts (the load cells do not see them)
        for j, (il, ir) in enumerate(((0, 1), (2, 3))):
            if k_arb[j]:
                f_bar = k_arb[j] * (comp[il] - comp[ir])
                Fs[il] += f_bar
                Fs[ir] -= f_bar
        # --- tyre horizontal forces ----------------------------------------------------
        vxe = vx if vx > 1.0 else 1.0
        alpha_f = delta - math.atan((vy + a * r) / vxe)
        alpha_r = -math.atan((vy - b * r) / vxe)
        for i in range(4):
            fz = Ft[i]
            al = alpha_f if i < 2 else alpha_r
            fy = mu * fz * math.sin(C * math.atan(Bt * al))
            share = front_share if i < 2 else 1.0 - front_share
            fx = 0.5 * share * fx_total
            cap = 0.95 * mu * fz
            fx = max(-cap, min(cap, fx))
            lim = math.sqrt(max(0.0, (mu * fz) ** 2 - fx * fx))
            fy = max(-lim, min(lim, fy))
            Fx[i], Fy[i] = fx, fy
        cd_, sd_ = math.cos(delta), math.sin(delta)
        FXw = [Fx[i] * cd_ - Fy[i] * sd_ if i < 2 else Fx[i] for i in range(4)]
        FYw = [Fx[i] * sd_ + Fy[i] * cd_ if i < 2 else Fy[i] for i in range(4)]
        f_aero = 0.5 * 1.2 * v.aero_cda_m2 * vx * abs(vx)
        f_rr = v.rolling_resistance * M * G * math.tanh(vx / 0.2)
        FX = sum(FXw) - f_aero - f_rr + M * gx
        FY = sum(FYw) + M * gy
        MZ = sum(x_w[i] * FYw[i] - y_w[i] * FXw[i] for i in range(4))
        ax_cg, ay_cg = FX / M, FY / M
        rdot = MZ / v.yaw_inertia_kgm2
        # --- linkage forces ------------------------------------------------------------
        ayb = ay_cg - gy
        axb = ax_cg - gx
        F_lat = ((ms_now * ayb * b + Izs * rdot) / L, (ms_now * ayb * a - Izs * rdot) / L)
        FY_ax = (FYw[0] + FYw[1], FYw[2] + FYw[3])
        FX_ax = (FXw[0] + FXw[1], FXw[2] + FXw[3])
        F_lon = (FX_ax[0] - mu_ax[0] * axb - 0.5 * f_rr, FX_ax[1] - mu_ax[1] * axb - 0.5 * f_rr)
        V_pan = 0.0 if indep[0] else F_lat[0] * tan_pan          # rod's vertical component on the body
        V_f = -F_lon[0] * tan_ad                                  # anti-dive
        V_r = F_lon[1] * tan_as                                   # anti-squat
        # independent wheels: links through the roll centre push the body down on the inside
        for j, (il, ir) in enumerate(((0, 1), (2, 3))):
            if indep[j]:
                jack = 0.5 * F_lat[j] * hrc[j] / (B / 2)
                Fj[il], Fj[ir] = -jack, jack
        # --- body ----------------------------------------------------------------------
        Fz_body = sum(Fs) + V_pan + V_f + V_r - ms_now * gn + Fj[0] + Fj[1] + Fj[2] + Fj[3]
        Mx = (sum(ys[i] * Fs[i] for i in range(4)) + y_pan_body * V_pan - y_cg * (Fj[0] + Fj[1] + Fj[2] + Fj[3])
              + (hcg - hrc[0]) * F_lat[0] + (hcg - hrc[1]) * F_lat[1] + ms_now * gn * (hcg - h_ra) * phi)
        My = (-sum(xs[i] * Fs[i] for i in range(4)) - a * V_f + b * V_r - a * V_pan
              + (hpc[0] - hcg) * F_lon[0] + (hpc[1] - hcg) * F_lon[1] + (v.aero_height_m - hcg) * (-f_aero)
              + ms_now * gn * hcg * 0.3 * th - a * (Fj[0] + Fj[1]) + b * (Fj[2] + Fj[3]))
        if ms_now != ms:                                          # payload weight at its position
            xp, yp, _ = v.payload_pos_m
            Mx += -yp * v.payload_kg * gn
            My += xp * v.payload_kg * gn
        zdd = Fz_body / ms_now
        phidd = Mx / v.roll_inertia_kgm2
        thdd = My / v.pitch_inertia_kgm2
        # --- axles ---------------------------------------------------------------------
        zadd = [0.0, 0.0]
        padd = [0.0, 0.0]
        for j, (il, ir) in enumerate(((0, 1), (2, 3))):
            Vj = (V_pan + V_f) if j == 0 else V_r
            if indep[j]:
                for i in (il, ir):
                    zudd[i] = (Ft[i] - Fs[i] - Fj[i] - 0.5 * Vj - v.unsprung_mass_kg[i] * gn) / v.unsprung_mass_kg[i]
                continue
            fz_a = Ft[il] + Ft[ir] - Fs[il] - Fs[ir] - Vj - mu_ax[j] * gn
            mx_a = ((B / 2) * (Ft[il] - Ft[ir]) - (s_tr / 2) * (Fs[il] - Fs[ir])
                    + (hrc[j] - hw) * F_lat[j] + hw * FY_ax[j])
            if j == 0:
                mx_a += -y_pan_axle * V_pan
            zadd[j] = fz_a / mu_ax[j]
            padd[j] = mx_a / v.axle_roll_inertia_kgm2
        # --- sensors -------------------------------------------------------------------
        if True:
            out["t_s"][k] = t
            for i, c in enumerate(CORNERS):
                j = ax_of[i]
                out[f"strut_force_{c}_N"][k] = Fmeas[i]
                out[f"strut_disp_{c}_m"][k] = comp[i]
                out[f"az_body_{c}_mps2"][k] = gn * math.cos(phi) * math.cos(th) + zdd + ys[i] * phidd - xs[i] * thdd + bias_body[i]
                acc_u = zudd[i] if indep[j] else zadd[j] + side[i] * (B / 2) * padd[j]
                out[f"az_unsprung_{c}_mps2"][k] = gn + acc_u + bias_unspr[i]
                out[f"true_tire_fz_{c}_N"][k] = Ft[i]
            fz_road = gn + zdd
            out["ax_mps2"][k] = axb * math.cos(th) - fz_road * math.sin(th) - r * r * rx - rdot * ry + thdd * rz + bias_imu[0]
            out["ay_mps2"][k] = ayb * math.cos(phi) + fz_road * math.sin(phi) - r * r * ry + rdot * rx - phidd * rz + bias_imu[1]
            out["az_mps2"][k] = fz_road * math.cos(phi) * math.cos(th) + phidd * ry - thdd * rx + bias_imu[2]
            out["roll_rate_radps"][k] = phid
            out["pitch_rate_radps"][k] = thd
            out["yaw_rate_radps"][k] = r
            out["speed_mps"][k] = vx
            out["steer_rad"][k] = delta
            out["true_roll_rad"][k] = phi
            out["true_pitch_rad"][k] = th
            out["true_ax_mps2"][k] = ax_cg
            out["true_ay_mps2"][k] = ay_cg
            out["true_sprung_mass_kg"][k] = ms_now
            for i, c in enumerate(CORNERS):
                out[f"true_strut_friction_{c}_N"][k] = fric[i]
        for i, c in enumerate(CORNERS):
            if lift[c] is None and Ft[i] <= 0.0 and t > 0.5:
                lift[c] = t
                first_lift_t = t if first_lift_t is None else first_lift_t
        if (maneuver.stop_after_lift_s is not None and first_lift_t is not None
                and t >= first_lift_t + maneuver.stop_after_lift_s):
            n_done = k + 1
            stopped_early = True
            break
        if abs(phi) > math.radians(12.0):                        # beyond the small-angle model
            n_done = k + 1
            stopped_early = True
            break
        # --- integrate (semi-implicit Euler) -------------------------------------------
        vx += (ax_cg + r * vy) * dt_s
        vy += (ay_cg - r * vx) * dt_s
        r += rdot * dt_s
        psi += r * dt_s
        X += (vx * math.cos(psi) - vy * math.sin(psi)) * dt_s
        Y += (vx * math.sin(psi) + vy * math.cos(psi)) * dt_s
        ds = vx * dt_s
        kap_s = maneuver.curvature(s) if maneuver.curvature is not None else 0.0
        e_y += (vx * math.sin(e_psi) + vy * math.cos(e_psi)) * dt_s
        e_psi += (r - kap_s * vx) * dt_s
        s += ds
        zd += zdd * dt_s
        z += zd * dt_s
        phid += phidd * dt_s
        phi += phid * dt_s
        thd += thdd * dt_s
        th += thd * dt_s
        for j in range(2):
            zad[j] += zadd[j] * dt_s
            za[j] += zad[j] * dt_s
            pad[j] += padd[j] * dt_s
            pa[j] += pad[j] * dt_s
        for i in range(4):
            if indep[ax_of[i]]:
                zud[i] += zudd[i] * dt_s
                zu[i] += zud[i] * dt_s
    # sensors sample every `every` integration steps; the rows of the log are those samples
    cols = {k_: arr[:n_done:every].copy() for k_, arr in out.items()}
    _add_sensor_noise(cols, v, rng)
    side_car = v.sidecar()
    side_car["source"] = f"rt sim {maneuver.name} (tools/sim, seed {seed}): {maneuver.notes}"
    side_car["maneuver"] = maneuver.name
    side_car["truth"]["wheel_lift_s"] = lift
    if v.payload_kg and not math.isinf(v.payload_time_s):
        xp, yp, _ = v.payload_pos_m
        m2 = ms + v.payload_kg
        side_car["truth"]["after_payload"] = {
            "sprung_mass_kg": m2, "a_m": a - v.payload_kg * xp / m2, "l_m": v.l_m - v.payload_kg * yp / m2,
        }
    return SimResult(cols, side_car, lift, stopped_early)


def _add_sensor_noise(cols: dict[str, np.ndarray], v: Vehicle, rng: np.random.Generator) -> None:
    sn = v.sensors
    n = cols["t_s"].size

    def noisy(name: str, std: float, quant: float = 0.0) -> None:
        x = cols[name]
        x += rng.normal(0.0, std, n)
        if quant > 0:
            np.round(x / quant, out=x)
            x *= quant

    for c in CORNERS:
        noisy(f"strut_force_{c}_N", sn.strut_force_noise_N, sn.strut_force_quant_N)
        noisy(f"strut_disp_{c}_m", sn.strut_disp_noise_m)
        noisy(f"az_body_{c}_mps2", sn.accel_noise_mps2)
        noisy(f"az_unsprung_{c}_mps2", sn.accel_noise_mps2)
    for name in ("ax_mps2", "ay_mps2", "az_mps2"):
        noisy(name, sn.imu_noise_mps2)
    for name in ("roll_rate_radps", "pitch_rate_radps", "yaw_rate_radps"):
        noisy(name, sn.gyro_noise_radps)
