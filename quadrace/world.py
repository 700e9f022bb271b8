"""Build the MuJoCo model: ground + gate frames of a track + N copies of the drone asset.

Built with MuJoCo's native ``MjSpec`` rather than ``dm_control.mjcf``: it compiles straight from the spec (no XML
round trip), attaches N prefixed copies of one asset cheaply, and lets us override mass/inertia from the drone
YAML (the single source of truth) before compiling. Compiling 256 drones takes well under a second.

Collision filtering: drone hulls have contype=1, conaffinity=0; ground and gate bars contype=0, conaffinity=1.
MuJoCo makes a contact when (contype_a & conaffinity_b) or (contype_b & conaffinity_a), so drones hit gates and
ground but never each other, and static geoms never pair up.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from quadrace import ASSETS_DIR
from quadrace.drone import DroneParams
from quadrace.rotations import matrix_to_quat
from quadrace.track import GATE_DEPTH, Track

DRONE_XML = ASSETS_DIR / "drones" / "4s.xml"


@dataclass
class World:
    """A compiled model with index maps. ``geom_drone[g]`` = drone index of geom g or -1; ``geom_kind[g]`` =
    0 none, 1 ground, 2 gate bar."""

    model: mujoco.MjModel
    data: mujoco.MjData
    num_drones: int
    body_ids: np.ndarray  # (B,) body id of each drone
    geom_drone: np.ndarray  # (ngeom,)
    geom_kind: np.ndarray  # (ngeom,)

    GROUND, GATE = 1, 2


def _gate_bars(track: Track, gi: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre in gate axes, half sizes) of the 4 bars of gate gi."""
    s, b = float(track.gate_size[gi]), float(track.gate_bar[gi])
    off = 0.5 * (s + b)
    half_long = 0.5 * (s + 2 * b)
    d = 0.5 * GATE_DEPTH
    return [
        (np.array([0, 0, off]), np.array([d, half_long, 0.5 * b])),  # top
        (np.array([0, 0, -off]), np.array([d, half_long, 0.5 * b])),  # bottom
        (np.array([0, off, 0]), np.array([d, 0.5 * b, 0.5 * s])),  # left
        (np.array([0, -off, 0]), np.array([d, 0.5 * b, 0.5 * s])),  # right
    ]


def _add_scenery(spec: mujoco.MjSpec, ground: mujoco.MjsGeom) -> None:
    """Visual assets for rendering only (quadrace.render): a sky gradient and a grid floor; no effect on physics."""
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.45, 0.65, 0.9], rgb2=[0.95, 0.97, 1.0], width=32, height=192)
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.30, 0.40, 0.30], rgb2=[0.36, 0.46, 0.36], mark=mujoco.mjtMark.mjMARK_EDGE,
                     markrgb=[0.8, 0.85, 0.8], width=64, height=64)
    mat = spec.add_material(name="grid")
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    mat.texrepeat = [100.0, 100.0]  # 2 m squares on the 200 m plane (small textures: software GL renders fast)
    ground.material = "grid"
    ground.rgba = [1.0, 1.0, 1.0, 1.0]


def build_world(drone: DroneParams, track: Track, num_drones: int, physics_dt: float = 0.0025,
                scenery: bool = False) -> World:
    """``scenery``: add sky and floor textures (rendering only; the physics is the same either way)."""
    spec = mujoco.MjSpec()
    spec.modelname = f"quadrace_{track.name}_{num_drones}"
    spec.option.timestep = physics_dt
    spec.option.gravity = [0.0, 0.0, -drone.gravity]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    # Contacts are only for crash detection; a small margin-free soft contact is enough.
    ground = spec.worldbody.add_geom()
    ground.name = "ground"
    ground.type = mujoco.mjtGeom.mjGEOM_PLANE
    ground.size = [100.0, 100.0, 0.1]
    ground.contype, ground.conaffinity = 0, 1
    ground.rgba = [0.35, 0.4, 0.35, 1.0]
    if scenery:
        _add_scenery(spec, ground)
    for gi in range(track.num_gates):
        R = track.gate_rot[gi]
        quat = matrix_to_quat(R)
        for k, (centre, half) in enumerate(_gate_bars(track, gi)):
            g = spec.worldbody.add_geom()
            g.name = f"gate{gi}_bar{k}"
            g.type = mujoco.mjtGeom.mjGEOM_BOX
            g.size = half.tolist()
            g.pos = (track.gate_pos[gi] + R @ centre).tolist()
            g.quat = quat.tolist()
            g.contype, g.conaffinity = 0, 1
            g.rgba = [0.95, 0.45, 0.05, 1.0]
    xml = DRONE_XML.read_text()
    for i in range(num_drones):
        child = mujoco.MjSpec.from_string(xml)
        body = child.body("drone")
        body.mass = drone.mass
        body.inertia = drone.inertia.tolist()
        body.explicitinertial = True
        hull = child.geom("hull")
        hull.size = drone.collision_half_size.tolist()
        frame = spec.worldbody.add_frame()
        frame.pos = (track.start_pos + np.array([0.0, 0.0, 0.5 * i])).tolist()  # placeholder, reset moves it
        frame.attach_body(body, f"d{i}_", "")
    model = spec.compile()
    data = mujoco.MjData(model)
    body_ids = np.array([model.body(f"d{i}_drone").id for i in range(num_drones)])
    geom_drone = np.full(model.ngeom, -1, dtype=np.int64)
    geom_kind = np.zeros(model.ngeom, dtype=np.int64)
    geom_kind[model.geom("ground").id] = World.GROUND
    for gi in range(track.num_gates):
        for k in range(4):
            geom_kind[model.geom(f"gate{gi}_bar{k}").id] = World.GATE
    for i in range(num_drones):
        geom_drone[model.geom(f"d{i}_hull").id] = i
    # Free joints of drones are the only joints: qpos (B, 7), qvel (B, 6) in drone order.
    assert model.nq == 7 * num_drones and model.nv == 6 * num_drones
    return World(model, data, num_drones, body_ids, geom_drone, geom_kind)
