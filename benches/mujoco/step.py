#!/usr/bin/env python3
"""Times MuJoCo's step on the manikin of the project's step benchmark (src/cmd/bench/step.rs).

The default manikin (stature 1.75 m, mass 75 kg, as `manikin model` writes it) is converted from
URDF to MJCF here (xml.etree, no other converter), stood on a floor plane at z = 0, and its five
control-point links (pelvis, head, left_hand, right_hand, left_foot) are welded to mocap bodies
that move as the benchmark's targets do: the initial pose translated by (s, s, 0), with
s = 0.05 sin(k 1e-3) at step k, dt = 1 ms.

Each case (integrator x contacts on/off) runs a warm-up, then times `mj_step(m, d, nstep=B)`
batches (the mocap poses set once per batch, outside the timed call) and reports per-step
percentiles, mean contacts and constraint rows. JSON on stdout, a summary on stderr.

    python3 benches/mujoco/step.py --manikin target/release/manikin
    python3 benches/mujoco/step.py --urdf m.urdf --xml-out m.xml

Exit status: 0 on success, 2 on bad input (missing file, unparsable or unsupported URDF, MuJoCo
compile error), 3 when the simulation goes wrong (non-finite state, MuJoCo warnings that reset it).
"""

import argparse
import gc
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

try:
    import numpy as np
    import mujoco
except ImportError as e:  # pragma: no cover
    sys.stderr.write(f"step.py: needs numpy and mujoco (pip install mujoco): {e}\n")
    sys.exit(2)

# The control points of the benchmark: the first five of shm_types::point::NAMES, each the frame of
# the link of the same name.
POINT_LINKS = ["pelvis", "head", "left_hand", "right_hand", "left_foot"]

# engine::model::anthropometry::spherical_limits (swing max, twist lower, twist upper; degrees): the
# project's loader puts these on the default manikin's spherical joints; `manikin model` does not
# write them into the URDF (a written URDF may carry them in a comment, which wins).
SPHERICAL_LIMITS_DEG = {
    "lumbar": (55.0, -10.0, 10.0),
    "thoracic": (30.0, -35.0, 35.0),
    "neck": (45.0, -60.0, 60.0),
    "right_shoulder": (170.0, -90.0, 70.0),
    "left_shoulder": (170.0, -70.0, 90.0),
    "right_hip": (120.0, -45.0, 45.0),
    "left_hip": (120.0, -45.0, 45.0),
}

INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}


class BadInput(Exception):
    pass


class SimFailure(Exception):
    pass


def log(msg=""):
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


# ---------------------------------------------------------------------------------------------
# Rigid transforms: (R 3x3 numpy, t 3 numpy).


def rpy_matrix(r, p, y):
    """URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z: Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def compose(a, b):
    return (a[0] @ b[0], a[0] @ b[1] + a[1])


def inverse(a):
    rt = a[0].T
    return (rt, -rt @ a[1])


IDENTITY = (np.eye(3), np.zeros(3))


def mat_to_quat(r):
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=float).reshape(9))
    return q


def fmt(v):
    return " ".join(repr(float(x)) if x != 0 else "0" for x in v)


# ---------------------------------------------------------------------------------------------
# URDF reading.


def parse_floats(text, n, what):
    try:
        v = [float(x) for x in text.split()]
    except (AttributeError, ValueError):
        raise BadInput(f"{what}: expected {n} numbers, got {text!r}")
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise BadInput(f"{what}: expected {n} finite numbers, got {text!r}")
    return v


def attr_float(el, name, what, default=None):
    s = el.get(name)
    if s is None:
        if default is None:
            raise BadInput(f"{what}: missing attribute `{name}`")
        return default
    return parse_floats(s, 1, f"{what} `{name}`")[0]


def origin_of(el, what):
    o = el.find("origin")
    if o is None:
        return IDENTITY
    xyz = parse_floats(o.get("xyz", "0 0 0"), 3, f"{what} origin xyz")
    rpy = parse_floats(o.get("rpy", "0 0 0"), 3, f"{what} origin rpy")
    return (rpy_matrix(*rpy), np.array(xyz))


SPHERICAL_COMMENT = re.compile(
    r"swing\s*<=\s*([-+0-9.eE]+)\s*rad.*?twist in \[\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*\]"
)


def read_urdf(path):
    try:
        parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
        root = ET.parse(path, parser=parser).getroot()
    except FileNotFoundError:
        raise BadInput(f"{path}: no such file")
    except ET.ParseError as e:
        raise BadInput(f"{path}: not well-formed XML: {e}")
    except OSError as e:
        raise BadInput(f"{path}: {e}")
    if root.tag != "robot":
        raise BadInput(f"{path}: the top element is <{root.tag}>, not <robot>")
    links = {}
    order = []
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise BadInput(f"{path}: a <link> without a name")
        if name in links:
            raise BadInput(f"{path}: link `{name}` defined twice")
        what = f"link `{name}`"
        link = {"name": name, "mass": 0.0, "com": np.zeros(3), "inertia": np.zeros((3, 3)), "geoms": []}
        ine = el.find("inertial")
        if ine is not None:
            r, t = origin_of(ine, what + " inertial")
            m = ine.find("mass")
            link["mass"] = attr_float(m, "value", what + " mass") if m is not None else 0.0
            if link["mass"] < 0:
                raise BadInput(f"{what}: negative mass {link['mass']}")
            link["com"] = t
            i = ine.find("inertia")
            if i is not None:
                g = lambda k: attr_float(i, k, what + " inertia", 0.0)  # noqa: E731
                ixx, iyy, izz, ixy, ixz, iyz = (g(k) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz"))
                local = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
                link["inertia"] = r @ local @ r.T
        for k, col in enumerate(el.findall("collision")):
            cwhat = f"{what} collision {k}"
            pose = origin_of(col, cwhat)
            geo = col.find("geometry")
            shapes = list(geo) if geo is not None else []
            shapes = [s for s in shapes if isinstance(s.tag, str)]
            if len(shapes) != 1:
                raise BadInput(f"{cwhat}: expected one shape in <geometry>")
            s = shapes[0]
            if s.tag == "capsule":
                # Bullet-style: `length` is the cylinder between the caps, along local z.
                size = [attr_float(s, "radius", cwhat), attr_float(s, "length", cwhat) / 2.0]
                gtype = "capsule"
            elif s.tag == "sphere":
                size = [attr_float(s, "radius", cwhat)]
                gtype = "sphere"
            elif s.tag == "box":
                size = [x / 2.0 for x in parse_floats(s.get("size"), 3, cwhat + " box size")]
                gtype = "box"
            elif s.tag == "cylinder":
                size = [attr_float(s, "radius", cwhat), attr_float(s, "length", cwhat) / 2.0]
                gtype = "cylinder"
            else:
                raise BadInput(f"{cwhat}: shape <{s.tag}> is not supported (capsule, sphere, box, cylinder)")
            if not all(x > 0 for x in size):
                raise BadInput(f"{cwhat}: {gtype} sizes must be positive, got {size}")
            link["geoms"].append({"type": gtype, "size": size, "pose": pose})
        links[name] = link
        order.append(name)
    if not links:
        raise BadInput(f"{path}: no <link>")
    joints = []
    child_of = {}
    for el in root.findall("joint"):
        name = el.get("name") or f"joint{len(joints)}"
        what = f"joint `{name}`"
        kind = el.get("type")
        p, c = el.find("parent"), el.find("child")
        if p is None or c is None or not p.get("link") or not c.get("link"):
            raise BadInput(f"{what}: needs <parent link> and <child link>")
        parent, child = p.get("link"), c.get("link")
        for n in (parent, child):
            if n not in links:
                raise BadInput(f"{what}: unknown link `{n}`")
        if child in child_of:
            raise BadInput(f"{what}: link `{child}` already has parent joint `{child_of[child]['name']}`")
        j = {"name": name, "type": kind, "parent": parent, "child": child, "origin": origin_of(el, what)}
        if kind in ("revolute", "continuous", "prismatic"):
            a = el.find("axis")
            axis = np.array(parse_floats(a.get("xyz", "1 0 0"), 3, what + " axis") if a is not None else [1.0, 0, 0])
            if np.linalg.norm(axis) < 1e-12:
                raise BadInput(f"{what}: zero axis")
            j["axis"] = axis / np.linalg.norm(axis)
            j["range"] = None
            lim = el.find("limit")
            if kind != "continuous":
                if lim is None:
                    raise BadInput(f"{what}: a {kind} joint needs <limit lower upper>")
                lo, hi = attr_float(lim, "lower", what, 0.0), attr_float(lim, "upper", what, 0.0)
                if lo > hi:
                    raise BadInput(f"{what}: limit lower {lo} > upper {hi}")
                j["range"] = (lo, hi)
        elif kind == "spherical":
            j["swing"] = None
            for node in el.iter():
                if node.tag is ET.Comment and node.text:
                    m = SPHERICAL_COMMENT.search(node.text)
                    if m:
                        j["swing"] = (float(m.group(1)), float(m.group(2)), float(m.group(3)))
                        j["swing_from"] = "comment"
            if j["swing"] is None and name in SPHERICAL_LIMITS_DEG:
                s, lo, hi = SPHERICAL_LIMITS_DEG[name]
                j["swing"] = (math.radians(s), math.radians(lo), math.radians(hi))
                j["swing_from"] = "spherical_limits table"
        elif kind in ("fixed", "floating"):
            pass
        elif kind is None:
            raise BadInput(f"{what}: no type")
        else:
            raise BadInput(f"{what}: joint type `{kind}` is not supported")
        joints.append(j)
        child_of[child] = j
    roots = [n for n in order if n not in child_of]
    if len(roots) != 1:
        raise BadInput(f"{path}: expected one root link, found {len(roots)}: {roots[:5]}")
    # Every link reachable from the root (no cycle, no orphan).
    children = {n: [] for n in order}
    for j in joints:
        children[j["parent"]].append(j)
    seen, stack = set(), [roots[0]]
    while stack:
        n = stack.pop()
        if n in seen:
            raise BadInput(f"{path}: the joints make a cycle at `{n}`")
        seen.add(n)
        stack.extend(j["child"] for j in children[n])
    if len(seen) != len(links):
        raise BadInput(f"{path}: links not connected to `{roots[0]}`: {sorted(set(links) - seen)[:5]}")
    for n, l in links.items():
        if l["mass"] > 0 and np.max(np.abs(l["inertia"])) == 0.0:
            raise BadInput(
                f"link `{n}` has mass {l['mass']} kg but no inertia tensor (a URDF rewritten by "
                "`manikin model --urdf` drops them): use the default manikin's URDF (`manikin model "
                "--stature S --mass M`), or a URDF with <inertia>"
            )
    return {"name": root.get("name", "robot"), "links": links, "order": order, "root": roots[0], "children": children}


# ---------------------------------------------------------------------------------------------
# MJCF writing.


def massless(link):
    return link["mass"] == 0.0 and not link["geoms"]


def build_mjcf(urdf, opts, root_z, mocap_poses=None):
    """MJCF text of `urdf`, the root link at height `root_z`; with `mocap_poses` ({link: (pos,
    quat)}) also the floor, the mocap bodies and their welds. Returns (xml, notes)."""
    links, children = urdf["links"], urdf["children"]
    notes = {"merged_links": [], "ball_ranges": {}, "ball_unlimited": [], "_joint_frames": {}}
    mj = ET.Element("mujoco", model=urdf["name"])
    # Radians (MJCF's default is degrees); inertias as given, never from the geoms.
    ET.SubElement(mj, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    ET.SubElement(mj, "option", timestep=repr(opts.timestep), gravity="0 0 -9.81", integrator="Euler")
    ET.SubElement(mj, "size", memory="64M")
    if opts.gap > 0:
        # MuJoCo 4.0.1 (checked on two spheres): a pair's margin and gap are the sums of its
        # geoms'; contacts are found within margin + gap, and only those within the margin (0
        # here: penetrating) get constraint rows. So a pair's detection range is `--gap`, forces
        # unchanged.
        d = ET.SubElement(mj, "default")
        ET.SubElement(d, "geom", gap=repr(opts.gap / 2.0))
    world = ET.SubElement(mj, "worldbody")
    if mocap_poses is not None and not opts.no_floor:
        ET.SubElement(world, "geom", name="floor", type="plane", size="0 0 1", pos="0 0 0")

    def add_joint(body, j, pose):
        """A joint of `j`'s type in `body`, its frame `pose` relative to the body's frame."""
        name = j["name"]
        notes["_joint_frames"][name] = pose
        if j["type"] in ("revolute", "continuous", "prismatic"):
            axis = pose[0] @ j["axis"]
            attrs = {
                "name": name,
                "type": "slide" if j["type"] == "prismatic" else "hinge",
                "pos": fmt(pose[1]),
                "axis": fmt(axis),
            }
            if j["range"] is not None:
                attrs["limited"] = "true"
                attrs["range"] = fmt(j["range"])
                if opts.limit_margin > 0:
                    attrs["margin"] = repr(opts.limit_margin)
            else:
                attrs["limited"] = "false"
            ET.SubElement(body, "joint", attrs)
        elif j["type"] == "spherical":
            attrs = {"name": name, "type": "ball", "pos": fmt(pose[1])}
            if opts.ball_limits == "swing" and j.get("swing") is not None:
                swing = min(j["swing"][0], math.pi)
                attrs["limited"] = "true"
                attrs["range"] = f"0 {swing!r}"
                if opts.limit_margin > 0:
                    attrs["margin"] = repr(opts.limit_margin)
                notes["ball_ranges"][name] = {"max_angle_rad": swing, "from": j["swing_from"]}
            else:
                attrs["limited"] = "false"
                notes["ball_unlimited"].append(name)
            ET.SubElement(body, "joint", attrs)
        elif j["type"] == "floating":
            raise BadInput(f"joint `{name}`: a floating joint below the root is not supported (MuJoCo frees top-level bodies only)")
        elif j["type"] != "fixed":
            raise BadInput(f"joint `{name}`: type {j['type']}")

    def emit(name, parent_el, body_pose, pending, free):
        """Body `name` at `body_pose` in `parent_el`'s frame; `pending` are (joint, pose of the joint
        frame in this link's frame) of massless links merged into this one."""
        link = links[name]
        kids = children[name]
        if massless(link) and len(kids) == 1 and not free and name not in POINT_LINKS and pending:
            # A massless link between two joints (a two-axis joint): MuJoCo rejects moving massless
            # bodies, so its joint moves into the child body, which is exact (the joints compose
            # in the same order, each about its own axis and centre).
            j = kids[0]
            t_vc = j["origin"]
            back = inverse(t_vc)
            moved = [(pj, compose(back, pp)) for pj, pp in pending]
            if j["type"] != "fixed":
                moved.append((j, IDENTITY))
            notes["merged_links"].append({"link": name, "into": j["child"]})
            emit(j["child"], parent_el, compose(body_pose, t_vc), moved, False)
            return
        body = ET.SubElement(parent_el, "body", name=name, pos=fmt(body_pose[1]), quat=fmt(mat_to_quat(body_pose[0])))
        if free:
            ET.SubElement(body, "freejoint", name="root")
        for pj, pp in pending:
            add_joint(body, pj, pp)
        if link["mass"] > 0:
            i = link["inertia"]
            ET.SubElement(
                body,
                "inertial",
                pos=fmt(link["com"]),
                mass=repr(link["mass"]),
                fullinertia=fmt([i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]),
            )
        for k, g in enumerate(link["geoms"]):
            ET.SubElement(
                body,
                "geom",
                name=f"{name}/{k}",
                type=g["type"],
                size=fmt(g["size"]),
                pos=fmt(g["pose"][1]),
                quat=fmt(mat_to_quat(g["pose"][0])),
            )
        for j in kids:
            emit(j["child"], body, j["origin"], [] if j["type"] == "fixed" else [(j, IDENTITY)], False)

    lift = (np.eye(3), np.array([0.0, 0.0, root_z]))
    root = urdf["root"]
    if massless(links[root]):
        # A `world`-like root: its children are top-level bodies (freed by a floating joint).
        notes["world_root"] = root
        for j in children[root]:
            pose = compose(lift, j["origin"])
            if j["type"] == "floating":
                emit(j["child"], world, pose, [], True)
            else:
                emit(j["child"], world, pose, [] if j["type"] == "fixed" else [(j, IDENTITY)], False)
    else:
        emit(root, world, lift, [], True)

    if mocap_poses is not None:
        eq = ET.SubElement(mj, "equality")
        for name in POINT_LINKS:
            pos, quat = mocap_poses[name]
            ET.SubElement(world, "body", name=f"target_{name}", mocap="true", pos=fmt(pos), quat=fmt(quat))
            # relpose: body2 relative to body1, here identity (the mocap body starts at the link).
            ET.SubElement(eq, "weld", name=f"weld_{name}", body1=f"target_{name}", body2=name, relpose="0 0 0 1 0 0 0")
    ET.indent(mj)
    return ET.tostring(mj, encoding="unicode"), notes


def compile_xml(xml):
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise BadInput(f"MuJoCo rejects the converted model: {e}")


def lowest_z(m, d):
    """Lowest world z of any geom of the manikin (plane excluded), and the geom's name."""
    best, who = math.inf, None
    for g in range(m.ngeom):
        t = m.geom_type[g]
        if t == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        c = d.geom_xpos[g]
        r = d.geom_xmat[g].reshape(3, 3)
        s = m.geom_size[g]
        rz = r[2]  # z components of the geom's axes
        if t == mujoco.mjtGeom.mjGEOM_SPHERE:
            z = c[2] - s[0]
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z = c[2] - s[1] * abs(rz[2]) - s[0]
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            z = c[2] - s[1] * abs(rz[2]) - s[0] * math.sqrt(max(0.0, 1.0 - rz[2] ** 2))
        elif t == mujoco.mjtGeom.mjGEOM_BOX:
            z = c[2] - sum(s[i] * abs(rz[i]) for i in range(3))
        else:
            continue
        if z < best:
            best, who = z, mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    return best, who


def convert(urdf, opts):
    """The benchmark's MJCF: standing (lowest geom on z = 0), floor, 5 welded mocap targets."""
    missing = [n for n in POINT_LINKS if n not in urdf["links"]]
    if missing:
        raise BadInput(f"the URDF has no link {missing} (control points {POINT_LINKS})")
    xml0, _ = build_mjcf(urdf, opts, 0.0)
    m0 = compile_xml(xml0)
    d0 = mujoco.MjData(m0)
    mujoco.mj_kinematics(m0, d0)
    zmin, geom = lowest_z(m0, d0)
    if not math.isfinite(zmin):
        raise BadInput("the URDF has no collision geometry to stand on")
    dz = -zmin
    poses = {}
    for n in POINT_LINKS:
        b = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_BODY, n)
        poses[n] = (d0.xpos[b] + np.array([0.0, 0.0, dz]), d0.xquat[b].copy())
    xml, notes = build_mjcf(urdf, opts, dz, poses)
    m = compile_xml(xml)
    fk = check_fk(urdf, m, notes)
    if fk[0] > 1e-9 or fk[1] > 1e-9:
        raise BadInput(f"conversion check failed: MuJoCo's body poses differ from the URDF's kinematics by {fk[0]:.3g} m / {fk[1]:.3g}")
    notes["fk_check_max_error"] = {"position_m": fk[0], "rotation": fk[1], "configurations": 20}
    del notes["_joint_frames"]
    notes["root_height_m"] = dz
    notes["lowest_geom"] = geom
    return m, xml, notes


def axis_angle(axis, angle):
    a = np.asarray(axis, dtype=float)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def quat_to_mat(q):
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(q, dtype=float))
    return r.reshape(3, 3)


def check_fk(urdf, m, notes, trials=20, seed=1):
    """Largest difference (m, and rotation-matrix entries) between the URDF's forward kinematics
    (parent ∘ origin ∘ joint motion, link by link) and MuJoCo's body poses, at random
    configurations within the limits: checks the conversion (frames, axes, merged joints)."""
    rng = np.random.default_rng(seed)
    links, children = urdf["links"], urdf["children"]
    frames = notes["_joint_frames"]
    worst_p, worst_r = 0.0, 0.0
    d = mujoco.MjData(m)
    for _ in range(trials):
        q = m.qpos0.copy()
        motion = {}
        for jid in range(m.njnt):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jid)
            adr = m.jnt_qposadr[jid]
            t = m.jnt_type[jid]
            if t == mujoco.mjtJoint.mjJNT_FREE:
                q[adr:adr + 3] = rng.uniform(-1, 1, 3)
                v = rng.normal(size=4)
                q[adr + 3:adr + 7] = v / np.linalg.norm(v)
            elif t == mujoco.mjtJoint.mjJNT_BALL:
                v = rng.normal(size=3)
                v /= np.linalg.norm(v)
                ang = rng.uniform(0, m.jnt_range[jid][1] if m.jnt_limited[jid] else math.pi)
                r_u = axis_angle(v, ang)  # in the URDF joint frame
                motion[name] = (r_u, np.zeros(3))
                pr = frames[name][0]
                q[adr:adr + 4] = mat_to_quat(pr @ r_u @ pr.T)
            else:
                lo, hi = m.jnt_range[jid] if m.jnt_limited[jid] else (-math.pi, math.pi)
                x = rng.uniform(lo, hi)
                q[adr] = x
                motion[name] = x
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        # The URDF side: the root at the free joint's pose.
        poses = {}
        root = urdf["root"]
        stack = []
        fj = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if fj and not notes.get("world_root"):
            a = m.jnt_qposadr[fj[0]]
            poses[root] = (quat_to_mat(q[a + 3:a + 7]), q[a:a + 3].copy())
            stack.append(root)
        else:
            continue
        while stack:
            n = stack.pop()
            for j in children[n]:
                p = compose(poses[n], j["origin"])
                if j["type"] in ("revolute", "continuous"):
                    p = compose(p, (axis_angle(j["axis"], motion[j["name"]]), np.zeros(3)))
                elif j["type"] == "prismatic":
                    p = compose(p, (np.eye(3), j["axis"] * motion[j["name"]]))
                elif j["type"] == "spherical":
                    p = compose(p, motion[j["name"]])
                poses[j["child"]] = p
                stack.append(j["child"])
        for n, (r, t) in poses.items():
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
            if b < 0:
                continue  # merged away
            worst_p = max(worst_p, float(np.max(np.abs(d.xpos[b] - t))))
            worst_r = max(worst_r, float(np.max(np.abs(d.xmat[b].reshape(3, 3) - r))))
    return worst_p, worst_r


# ---------------------------------------------------------------------------------------------
# Timing.


def contact_kinds(m, d, floor):
    """(floor, self, with constraint rows) contact counts of the current contact list."""
    n = d.ncon
    if n == 0:
        return 0, 0, 0
    g = d.contact.geom[:n]
    f = int(np.count_nonzero((g[:, 0] == floor) | (g[:, 1] == floor))) if floor >= 0 else 0
    return f, n - f, int(np.count_nonzero(d.contact.efc_address[:n] >= 0))


def efc_kinds(d):
    t = d.efc_type[: d.nefc]
    c = mujoco.mjtConstraint
    return (
        int(np.count_nonzero(t == c.mjCNSTR_EQUALITY)),
        int(np.count_nonzero(t == c.mjCNSTR_LIMIT_JOINT)),
        int(np.count_nonzero((t == c.mjCNSTR_CONTACT_PYRAMIDAL) | (t == c.mjCNSTR_CONTACT_ELLIPTIC) | (t == c.mjCNSTR_CONTACT_FRICTIONLESS))),
        int(np.count_nonzero(t == c.mjCNSTR_FRICTION_DOF)),
    )


def pair_name(m, g1, g2):
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"  # noqa: E731
    return f"{name(g1)} - {name(g2)}"


def contacts_list(m, d):
    out = []
    for i in range(d.ncon):
        c = d.contact[i]
        out.append({"pair": pair_name(m, c.geom1, c.geom2), "dist_m": float(c.dist), "z_m": float(c.pos[2])})
    return out


def percentiles(us):
    a = np.asarray(us)
    return {
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "min": float(a.min()),
        "max": float(a.max()),
    }


class Case:
    """One timed case: an integrator, contacts on or off, the pairs' gap; its own MjData, so that
    cases can run interleaved (in chunks, round robin) and share the machine's load."""

    def __init__(self, m, opts, integrator, contacts, floor, base_pos, mocap_ids, gap=None):
        self.m, self.opts, self.integrator, self.contacts, self.floor = m, opts, integrator, contacts, floor
        self.base_pos, self.mocap_ids, self.gap = base_pos, mocap_ids, gap
        self.B = opts.batch
        nb = max(1, opts.steps // self.B)
        self.nb, self.done = nb, 0
        self.times = np.empty(nb)
        self.ncon = np.empty(nb)
        self.nfloor = np.empty(nb)
        self.nself = np.empty(nb)
        self.nact = np.empty(nb)
        self.nefc = np.empty(nb)
        self.efc = np.empty((nb, 4))
        self.pairs = {}
        self.k = 0
        with self.options():
            self.d = mujoco.MjData(m)
            mujoco.mj_resetData(m, self.d)
            self.d.mocap_pos[:] = base_pos
            mujoco.mj_forward(m, self.d)
            self.pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
            self.z0 = float(self.d.xpos[self.pelvis][2])
            self.warmup_steps = max(1, opts.warmup // self.B) * self.B
            for _ in range(self.warmup_steps // self.B):
                self.set_targets()
                mujoco.mj_step(m, self.d, self.B)
                self.k += self.B
            self.after_warmup = contacts_list(m, self.d)

    class _Options:
        def __init__(self, case):
            self.c = case

        def __enter__(self):
            m, c = self.c.m, self.c
            self.saved = (m.opt.integrator, m.opt.disableflags, m.geom_gap.copy())
            m.opt.integrator = INTEGRATORS[c.integrator]
            if not c.contacts:
                m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
            if c.gap is not None:
                m.geom_gap[:] = c.gap / 2.0  # a pair's gap is the sum of its geoms'

        def __exit__(self, *exc):
            m = self.c.m
            m.opt.integrator, m.opt.disableflags = self.saved[0], self.saved[1]
            m.geom_gap[:] = self.saved[2]
            return False

    def options(self):
        return Case._Options(self)

    def set_targets(self):
        s = 0.05 * math.sin((self.k + 1) * 1e-3)
        self.d.mocap_pos[:] = self.base_pos + np.array([s, s, 0.0])

    def run(self, batches):
        """Times up to `batches` more batches."""
        m, d, B = self.m, self.d, self.B
        clock = time.perf_counter_ns
        step = mujoco.mj_step
        with self.options():
            gc_was = gc.isenabled()
            gc.disable()
            try:
                for b in range(self.done, min(self.nb, self.done + batches)):
                    self.set_targets()
                    t0 = clock()
                    step(m, d, B)
                    t1 = clock()
                    self.k += B
                    self.times[b] = (t1 - t0) / B / 1e3
                    self.ncon[b] = d.ncon
                    self.nfloor[b], self.nself[b], self.nact[b] = contact_kinds(m, d, self.floor)
                    self.nefc[b] = d.nefc
                    self.efc[b] = efc_kinds(d)
                    if b % 50 == 0:
                        for i in range(d.ncon):
                            c = d.contact[i]
                            key = pair_name(m, c.geom1, c.geom2)
                            self.pairs[key] = self.pairs.get(key, 0) + 1
                    self.done = b + 1
            finally:
                if gc_was:
                    gc.enable()
        if not np.all(np.isfinite(d.qpos)) or not np.all(np.isfinite(d.qvel)):
            raise SimFailure(f"{self.integrator}: non-finite state after {self.k} steps")

    def finished(self):
        return self.done >= self.nb

    def report(self):
        m, d, nb = self.m, self.d, self.nb
        warnings = {mujoco.mjtWarning(i).name: int(d.warning[i].number) for i in range(len(d.warning)) if d.warning[i].number}
        # Tracking error of the welded links against their targets.
        err = [float(np.linalg.norm(d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)] - d.mocap_pos[i])) for n, i in self.mocap_ids]
        feet_z = {}
        for n in ("left_foot", "right_foot"):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
            if b >= 0:
                feet_z[n] = float(d.xpos[b][2])
        sampled = max(1, (nb + 49) // 50)
        gap = self.gap if self.gap is not None else self.opts.gap
        return {
            "integrator": self.integrator,
            "contacts": "on" if self.contacts else "disabled (mjDSBL_CONTACT)",
            "pair_gap_m": gap,
            "steps": nb * self.B,
            "batch": self.B,
            "warmup_steps": self.warmup_steps,
            "time_us_per_step": percentiles(self.times),
            "ncon_mean": float(self.ncon.mean()),
            "ncon_min": int(self.ncon.min()),
            "ncon_max": int(self.ncon.max()),
            "ncon_floor_mean": float(self.nfloor.mean()),
            "ncon_self_mean": float(self.nself.mean()),
            "ncon_with_rows_mean": float(self.nact.mean()),
            "nefc_mean": float(self.nefc.mean()),
            "nefc_by_type_mean": {
                "equality (5 welds)": float(self.efc[:, 0].mean()),
                "joint limits": float(self.efc[:, 1].mean()),
                "contacts (pyramidal)": float(self.efc[:, 2].mean()),
                "dof friction": float(self.efc[:, 3].mean()),
            },
            "contact_pairs_seen": {p: round(c / sampled, 3) for p, c in sorted(self.pairs.items(), key=lambda x: -x[1])},
            "contacts_after_warmup": self.after_warmup,
            "weld_position_error_m_max": max(err) if err else 0.0,
            "pelvis_drop_m": self.z0 - float(d.xpos[self.pelvis][2]),
            "feet_frame_z_m": feet_z,
            "warnings": warnings,
        }


def run_cases(cases, chunk):
    """Round robin over `cases`, `chunk` batches at a time, until all are done."""
    while not all(c.finished() for c in cases):
        for c in cases:
            if not c.finished():
                c.run(chunk)


def call_overhead(opts):
    """Per-call cost of `mj_step` from Python, on a trivial model (one free sphere, no contact)."""
    m = mujoco.MjModel.from_xml_string(
        "<mujoco><option timestep='0.001'/><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>"
    )
    d = mujoco.MjData(m)
    clock = time.perf_counter_ns
    out = {}
    reps = 20000
    gc.disable()
    try:
        t = np.empty(reps)
        for i in range(reps):
            t0 = clock()
            t1 = clock()
            t[i] = t1 - t0
        out["timer_pair_ns_p50"] = float(np.median(t))
        for n in (0, 1, 10, 100):
            r = reps if n <= 10 else reps // 10
            t = np.empty(r)
            for i in range(r):
                t0 = clock()
                mujoco.mj_step(m, d, n)
                t1 = clock()
                t[i] = t1 - t0
            out[f"call_nstep_{n}_ns_p50"] = float(np.median(t))
    finally:
        gc.enable()
    # t(n) = c + n s: the call's fixed part and the trivial step.
    t1, t100 = out["call_nstep_1_ns_p50"], out["call_nstep_100_ns_p50"]
    s = (t100 - t1) / 99.0
    out["trivial_step_ns"] = s
    out["call_fixed_ns"] = t1 - s
    out["fixed_ns_per_step_at_batch"] = (t1 - s) / opts.batch
    return out


def host_info():
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cpu": cpu, "cpus": os.cpu_count(), "load_average": load, "python": platform.python_version(), "platform": platform.platform()}


# ---------------------------------------------------------------------------------------------


def get_urdf(opts, tmpdir):
    if opts.urdf:
        return opts.urdf, None
    exe = opts.manikin
    if not os.path.isfile(exe) or not os.access(exe, os.X_OK):
        raise BadInput(f"{exe}: no such executable (build it with `cargo build --release`, or pass --urdf)")
    out = os.path.join(tmpdir, "manikin.urdf")
    cmd = [exe, "model", "--stature", repr(opts.stature), "--mass", repr(opts.mass), "--out", out]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise BadInput(f"running {' '.join(cmd)}: {e}")
    if r.returncode != 0:
        raise BadInput(f"`{' '.join(cmd)}` exited with {r.returncode}: {r.stderr.strip()}")
    return out, " ".join(cmd)


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--urdf", help="the manikin's URDF (as `manikin model` writes it)")
    src.add_argument("--manikin", help="the manikin binary: runs `MANIKIN model --stature S --mass M --out TMP`")
    ap.add_argument("--stature", type=float, default=1.75, help="with --manikin (m; default 1.75)")
    ap.add_argument("--mass", type=float, default=75.0, help="with --manikin (kg; default 75)")
    ap.add_argument("--steps", type=int, default=20000, help="timed steps per case (default 20000)")
    ap.add_argument("--warmup", type=int, default=1000, help="steps before timing (default 1000)")
    ap.add_argument("--batch", type=int, default=10, help="steps per timed mj_step call (default 10)")
    ap.add_argument("--integrators", default="euler,rk4,implicitfast", help="comma-separated: euler, rk4, implicit, implicitfast")
    ap.add_argument("--no-free", action="store_true", help="skip the contacts-disabled cases")
    ap.add_argument("--chunk", type=int, default=100,
                    help="timed calls per case before moving to the next (round robin, so that all cases share the "
                         "machine's load; default 100; 0: each case to its end in turn)")
    ap.add_argument("--gap", type=float, default=0.0,
                    help="detection range of a pair (m): contacts found within it, constraint rows and forces only on penetration (default 0, MuJoCo's)")
    ap.add_argument("--match-contacts", type=int, default=0, metavar="N",
                    help="also run Euler with the pairs' gap widened (0.02 .. 0.8 m, the project's list) until >= N contacts at the initial pose")
    ap.add_argument("--limit-margin", type=float, default=0.0, help="joint limit margin (rad; default 0, MuJoCo's; the project uses 0.05)")
    ap.add_argument("--ball-limits", choices=["swing", "none"], default="swing",
                    help="ball joints limited to the swing cone's angle (MuJoCo limits the whole rotation angle), or unlimited")
    ap.add_argument("--no-floor", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--timestep", type=float, default=0.001, help=argparse.SUPPRESS)
    ap.add_argument("--xml-out", help="write the converted MJCF there")
    opts = ap.parse_args(argv)
    if opts.steps < 1 or opts.warmup < 0 or opts.batch < 1 or opts.chunk < 0:
        raise BadInput("--steps and --batch must be >= 1, --warmup and --chunk >= 0")
    if not (opts.gap >= 0 and opts.limit_margin >= 0 and math.isfinite(opts.gap) and math.isfinite(opts.limit_margin)):
        raise BadInput("--gap and --limit-margin must be finite and >= 0")
    integrators = [s.strip() for s in opts.integrators.split(",") if s.strip()]
    for s in integrators:
        if s not in INTEGRATORS:
            raise BadInput(f"--integrators: unknown `{s}` (euler, rk4, implicit, implicitfast)")

    host = host_info()
    with tempfile.TemporaryDirectory() as tmp:
        path, cmd = get_urdf(opts, tmp)
        urdf = read_urdf(path)
        m, xml, notes = convert(urdf, opts)
    if opts.xml_out:
        try:
            with open(opts.xml_out, "w") as f:
                f.write(xml)
        except OSError as e:
            raise BadInput(f"--xml-out {opts.xml_out}: {e}")

    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    mocap_ids = [(n, int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"target_{n}")])) for n in POINT_LINKS]
    base_pos = np.array(m.body_pos[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"target_{n}") for n in POINT_LINKS]])
    # The mocap rows follow the bodies' order in the model; base_pos must be in mocap-id order.
    base = np.zeros((m.nmocap, 3))
    for (n, i), p in zip(mocap_ids, base_pos):
        base[i] = p

    # Self-contacts present at the initial pose (non-adjacent links overlapping).
    d0 = mujoco.MjData(m)
    mujoco.mj_forward(m, d0)
    initial = contacts_list(m, d0)

    log(f"MuJoCo {mujoco.__version__}: {m.nbody - 1 - m.nmocap} bodies, nq {m.nq}, nv {m.nv}, {m.ngeom} geoms, "
        f"{m.neq} welds; pelvis at {notes['root_height_m']:.4f} m (lowest geom {notes['lowest_geom']} on z = 0)")
    log(f"merged massless links: {', '.join(x['link'] + '->' + x['into'] for x in notes['merged_links']) or 'none'}")
    log(f"contacts at the initial pose: {len(initial)}: " + "; ".join(f"{c['pair']} ({c['dist_m']*1e3:.2f} mm)" for c in initial))
    overhead = call_overhead(opts)
    log(f"python call overhead: mj_step fixed part {overhead['call_fixed_ns']/1e3:.2f} us per call "
        f"({overhead['fixed_ns_per_step_at_batch']/1e3:.3f} us per step at batch {opts.batch}); trivial model step "
        f"{overhead['trivial_step_ns']/1e3:.2f} us; nstep=0 call {overhead['call_nstep_0_ns_p50']/1e3:.2f} us")

    specs = [(integ, on) for integ in integrators for on in ([True] if opts.no_free else [True, False])]
    gap_match = None
    if opts.match_contacts > 0:
        # The smallest range of the project's list that finds N contacts at the initial pose.
        saved = m.geom_gap.copy()
        for gap_match in (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8):
            m.geom_gap[:] = gap_match / 2.0
            dd = mujoco.MjData(m)
            dd.mocap_pos[:] = base
            mujoco.mj_forward(m, dd)
            if dd.ncon >= opts.match_contacts:
                break
        m.geom_gap[:] = saved
    log(f"running {len(specs) + (gap_match is not None)} cases of {opts.steps} steps "
        + ("interleaved, " + str(opts.chunk) + " calls at a time" if opts.chunk > 0 else "one after the other"))
    objs = [Case(m, opts, integ, on, floor, base, mocap_ids) for integ, on in specs]
    if gap_match is not None:
        objs.append(Case(m, opts, "euler", True, floor, base, mocap_ids, gap=gap_match))
    if opts.chunk > 0:
        run_cases(objs, opts.chunk)
    else:
        for c in objs:
            run_cases([c], c.nb)
    cases = [c.report() for c in (objs[:-1] if gap_match is not None else objs)]
    matched = None
    if gap_match is not None:
        matched = objs[-1].report()
        matched["note"] = (f"pair gap {gap_match} m (contacts detected within it, rows only on penetration), the smallest "
                           f"of the project's list giving >= {opts.match_contacts} contacts at the initial pose")
    for c in cases + ([matched] if matched else []):
        t = c["time_us_per_step"]
        label = f"{c['integrator']:>12} contacts {'on ' if c['contacts'] == 'on' else 'off'}"
        if c is matched:
            label = f"{'euler':>12} gap {c['pair_gap_m']} m "
        log(f"{label}: p50 {t['p50']:7.2f}  p90 {t['p90']:7.2f}  p99 {t['p99']:7.2f} us/step; "
            f"ncon {c['ncon_mean']:.2f} (floor {c['ncon_floor_mean']:.2f}, self {c['ncon_self_mean']:.2f}; "
            f"{c['ncon_with_rows_mean']:.2f} with rows), nefc {c['nefc_mean']:.2f}"
            + (f"  warnings {c['warnings']}" if c["warnings"] else ""))
    first = cases[0]
    log("  contacts after the warm-up (" + first["integrator"] + "): "
        + "; ".join(f"{x['pair']} ({x['dist_m']*1e3:.2f} mm)" for x in first["contacts_after_warmup"]))
    log("  constraint rows (mean, " + first["integrator"] + "): " + ", ".join(f"{k} {v:.2f}" for k, v in first["nefc_by_type_mean"].items()))

    ratios = {}
    for integ in integrators:
        on = [c for c in cases if c["integrator"] == integ and c["contacts"] == "on"]
        off = [c for c in cases if c["integrator"] == integ and c["contacts"] != "on"]
        if on and off:
            ratios[integ] = on[0]["time_us_per_step"]["p50"] / off[0]["time_us_per_step"]["p50"]
    if ratios:
        log("contacts / free, p50: " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    for c in cases + ([matched] if matched else []):
        if c["contacts"] == "on" and c["ncon_floor_mean"] == 0 and not opts.no_floor:
            raise SimFailure(f"{c['integrator']}: no floor contact: the feet are not on the floor")

    report = {
        "what": "MuJoCo mj_step on the project's default manikin, 5 welded mocap targets moving as src/cmd/bench/step.rs's",
        "mujoco_version": mujoco.__version__,
        "urdf": path if cmd is None else None,
        "urdf_command": cmd,
        "host": host,
        "model": {
            "nq": m.nq, "nv": m.nv, "nbody": m.nbody, "ngeom": m.ngeom, "njnt": m.njnt, "neq": m.neq, "nmocap": m.nmocap,
            "mass_kg": float(sum(m.body_mass)),
            "root_height_m": notes["root_height_m"],
            "lowest_geom": notes["lowest_geom"],
        },
        "conversion": notes,
        "options": {
            "timestep": m.opt.timestep,
            "gravity": list(map(float, m.opt.gravity)),
            "cone": mujoco.mjtCone(m.opt.cone).name,
            "solver": mujoco.mjtSolver(m.opt.solver).name,
            "jacobian": mujoco.mjtJacobian(m.opt.jacobian).name,
            "iterations": m.opt.iterations,
            "tolerance": m.opt.tolerance,
            "condim": int(m.geom_condim[0]) if m.ngeom else None,
            "friction": list(map(float, m.geom_friction[0])) if m.ngeom else None,
            "geom_margin": 0.0,
            "pair_gap": opts.gap,
            "joint_limit_margin": opts.limit_margin,
            "weld_solref": list(map(float, m.eq_solref[0])) if m.neq else None,
            "filterparent": "on (MuJoCo default: parent-child contacts excluded)",
            "self_collision": "on (MuJoCo default contype = conaffinity = 1)",
            "ball_limits": opts.ball_limits,
        },
        "contacts_initial_pose": initial,
        "python_call_overhead": overhead,
        "cases": cases,
        "matched_contacts": matched,
        "contacts_over_free_p50": ratios,
    }
    json.dump(report, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except BadInput as e:
        log(f"step.py: {e}")
        sys.exit(2)
    except SimFailure as e:
        log(f"step.py: simulation failed: {e}")
        sys.exit(3)
