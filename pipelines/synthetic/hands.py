"""The sample hand model as URDF and MJCF text (a palm mesh and four two-link fingers and a thumb)."""

from __future__ import annotations

import trimesh

from pipelines.synthetic.demos import SAMPLE_JOINT_LOWER, SAMPLE_JOINT_UPPER

_FINGERS = (("index", 0.03), ("middle", 0.01), ("ring", -0.01), ("pinky", -0.03))


def urdf_link(name: str, geometry: str = "", origin: str = "0 0 0") -> str:
    """A URDF ``<link>``: with a collision ``geometry`` element (at ``origin``, metres), or empty."""
    if not geometry:
        return f'  <link name="{name}"/>\n'
    return (
        f'  <link name="{name}">\n    <collision>\n      <origin xyz="{origin}" rpy="0 0 0"/>\n'
        f"      <geometry>{geometry}</geometry>\n    </collision>\n  </link>\n"
    )


def urdf_joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: str = "0 0 0",
    rpy: str = "0 0 0",
    axis: str = "0 0 1",
    limits: tuple[float, float] | None = None,
    mimic: str | None = None,
    multiplier: float = 1.0,
) -> str:
    """A URDF ``<joint>`` (origin in metres and radians; ``limits`` in the joint's units; ``mimic`` names
    the joint it follows at ``multiplier``)."""
    out = (
        f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        f'    <origin xyz="{xyz}" rpy="{rpy}"/>\n'
    )
    if kind != "fixed":
        out += f'    <axis xyz="{axis}"/>\n'
        lo, hi = limits or (-3.1416, 3.1416)
        out += f'    <limit lower="{lo}" upper="{hi}" effort="10" velocity="3"/>\n'
    if mimic:
        out += f'    <mimic joint="{mimic}" multiplier="{multiplier}" offset="0.0"/>\n'
    return out + "  </joint>\n"


def sample_hand_urdf(palm_mesh: str) -> str:
    """URDF of the sample robot: a 7-joint gantry (no geometry) carrying a five-finger hand.

    Hand frame: palm centred at the origin, palm normal +y (the grasp side), fingers along +z,
    spread along x; fingers flex towards +y. The palm is a mesh (``palm_mesh``, stored at 10x
    scale with scale="0.1 0.1 0.1"), the fingers are cylinders, the thumb base a sphere;
    the intermediate finger joints mimic the proximal ones.
    """
    lo, hi = SAMPLE_JOINT_LOWER, SAMPLE_JOINT_UPPER
    parts = ['<?xml version="1.0"?>\n<robot name="pdx_sample_hand">\n', urdf_link("base_link")]
    axes = ("1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0", "0 0 1")
    parent = "base_link"
    for i, axis in enumerate(axes):
        child = f"link_{i + 1}" if i < 6 else "hand_base_link"
        kind = "prismatic" if i < 3 else "revolute"
        if child == "hand_base_link":
            parts.append(urdf_link(child, f'<mesh filename="{palm_mesh}" scale="0.1 0.1 0.1"/>'))
        else:
            parts.append(urdf_link(child))
        parts.append(urdf_joint(f"joint_{i + 1}", kind, parent, child, axis=axis, limits=(lo[i], hi[i])))
        parent = child
    for k, (finger, x) in enumerate(_FINGERS):
        prox, inter = f"{finger}_proximal", f"{finger}_intermediate"
        parts.append(urdf_link(prox, '<cylinder radius="0.008" length="0.045"/>', "0 0 0.0225"))
        parts.append(urdf_link(inter, '<cylinder radius="0.007" length="0.035"/>', "0 0 0.0175"))
        parts.append(
            urdf_joint(
                f"{prox}_joint",
                "revolute",
                "hand_base_link",
                prox,
                f"{x} 0 0.045",
                axis="-1 0 0",
                limits=(lo[9 + k], hi[9 + k]),
            )
        )
        parts.append(
            urdf_joint(
                f"{inter}_joint",
                "revolute",
                prox,
                inter,
                "0 0 0.045",
                axis="-1 0 0",
                limits=(lo[9 + k], hi[9 + k]),
                mimic=f"{prox}_joint",
            )
        )
    parts.append(urdf_link("thumb_proximal_base", '<sphere radius="0.01"/>'))
    parts.append(urdf_link("thumb_proximal", '<cylinder radius="0.009" length="0.04"/>', "0 0 0.02"))
    parts.append(urdf_link("thumb_intermediate", '<cylinder radius="0.008" length="0.03"/>', "0 0 0.015"))
    parts.append(
        urdf_joint(
            "thumb_proximal_yaw_joint",
            "revolute",
            "hand_base_link",
            "thumb_proximal_base",
            "0.045 0 -0.02",
            limits=(lo[7], hi[7]),
        )
    )
    parts.append(
        urdf_joint(
            "thumb_proximal_pitch_joint",
            "revolute",
            "thumb_proximal_base",
            "thumb_proximal",
            rpy="-1.5707963 0 0",
            axis="-1 0 0",
            limits=(lo[8], hi[8]),
        )
    )
    parts.append(
        urdf_joint(
            "thumb_intermediate_joint",
            "revolute",
            "thumb_proximal",
            "thumb_intermediate",
            "0 0 0.04",
            axis="-1 0 0",
            limits=(lo[8], hi[8]),
            mimic="thumb_proximal_pitch_joint",
        )
    )
    parts.append("</robot>\n")
    return "".join(parts)


def palm_mesh_obj() -> str:
    """The palm, a 8 x 2 x 9 cm box centred on the hand origin, written at 10x scale (OBJ text)."""
    tm = trimesh.creation.box(extents=(0.8, 0.2, 0.9))
    return trimesh.exchange.obj.export_obj(tm, include_normals=False, include_texture=False, header=None)


def sample_hand_mjcf(palm_mesh: str) -> str:
    """The sample robot of :func:`sample_hand_urdf` as MJCF: the same bodies, joints and geometry, the
    intermediate finger joints coupled to the proximal ones by joint equalities."""
    inertial = '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
    lo, hi = SAMPLE_JOINT_LOWER, SAMPLE_JOINT_UPPER

    def joint(name: str, kind: str, axis: str, k: int) -> str:
        return f'<joint name="{name}" type="{kind}" axis="{axis}" range="{lo[k]} {hi[k]}" limited="true"/>'

    axes = ("1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0", "0 0 1")
    body_open = []
    for i, axis in enumerate(axes):
        name = f"link_{i + 1}" if i < 6 else "hand_base_link"
        kind = "slide" if i < 3 else "hinge"
        geom = '<geom type="mesh" mesh="palm"/>' if name == "hand_base_link" else ""
        body_open.append(f'<body name="{name}">{inertial}{joint(f"joint_{i + 1}", kind, axis, i)}{geom}')
    hand = []
    for k, (finger, x) in enumerate(_FINGERS):
        prox, inter = f"{finger}_proximal", f"{finger}_intermediate"
        hand.append(
            f'<body name="{prox}" pos="{x} 0 0.045">{inertial}{joint(prox + "_joint", "hinge", "-1 0 0", 9 + k)}'
            f'<geom type="cylinder" size="0.008 0.0225" pos="0 0 0.0225"/>'
            f'<body name="{inter}" pos="0 0 0.045">{inertial}{joint(inter + "_joint", "hinge", "-1 0 0", 9 + k)}'
            f'<geom type="cylinder" size="0.007 0.0175" pos="0 0 0.0175"/></body></body>'
        )
    hand.append(
        f'<body name="thumb_proximal_base" pos="0.045 0 -0.02">{inertial}'
        f'{joint("thumb_proximal_yaw_joint", "hinge", "0 0 1", 7)}<geom type="sphere" size="0.01"/>'
        f'<body name="thumb_proximal" euler="-1.5707963 0 0">{inertial}'
        f"{joint('thumb_proximal_pitch_joint', 'hinge', '-1 0 0', 8)}"
        f'<geom type="cylinder" size="0.009 0.02" pos="0 0 0.02"/>'
        f'<body name="thumb_intermediate" pos="0 0 0.04">{inertial}'
        f"{joint('thumb_intermediate_joint', 'hinge', '-1 0 0', 8)}"
        f'<geom type="cylinder" size="0.008 0.015" pos="0 0 0.015"/></body></body></body>'
    )
    couplings = [(f"{f}_intermediate_joint", f"{f}_proximal_joint") for f, _ in _FINGERS]
    couplings.append(("thumb_intermediate_joint", "thumb_proximal_pitch_joint"))
    equality = "".join(f'<joint joint1="{a}" joint2="{b}" polycoef="0 1 0 0 0"/>' for a, b in couplings)
    return (
        f'<mujoco model="pdx_sample_hand">\n  <compiler angle="radian"/>\n'
        f'  <asset><mesh name="palm" file="{palm_mesh}" scale="0.1 0.1 0.1"/></asset>\n'
        f"  <worldbody>\n    {''.join(body_open)}{''.join(hand)}{'</body>' * len(body_open)}\n  </worldbody>\n"
        f"  <equality>{equality}</equality>\n</mujoco>\n"
    )
