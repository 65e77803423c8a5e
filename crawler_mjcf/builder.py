"""Variants of the crawler model: link lengths, link masses, floor friction, N-link arms.

:func:`build` edits the default MJCF file (``crawler.xml``) and returns the
variant's MJCF text; with no arguments it returns the file's text unchanged.

An N-link arm keeps the shoulder of the default model and replaces its elbow by
N - 1 hinges that share the elbow's range equally (each gets 1/(N-1) of it), so
that the arm folded all the way has the same total bend as the two-link arm.
Unless given, the N links share the default arm's total length (0.20 m) and
total mass (0.06 kg) equally. The home keyframe puts every joint at mid range.
"""

from __future__ import annotations

import math
import numbers
import xml.etree.ElementTree as ET
from collections.abc import Sequence

DEFAULT_N_LINKS = 2


def _model_path():
    from crawler_mjcf import MODEL_PATH

    return MODEL_PATH


def _positive_list(name: str, values, n: int | None) -> list[float] | None:
    if values is None:
        return None
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        try:
            values = list(values)
        except TypeError:
            raise ValueError(f"{name} must be a sequence of numbers, got {values!r}") from None
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ValueError(f"{name}[{i}] must be a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"{name}[{i}] must be finite, got {v}")
        if v <= 0.0:
            raise ValueError(f"{name}[{i}] must be positive, got {v}")
        out.append(v)
    if n is not None and len(out) != n:
        raise ValueError(f"{name} has {len(out)} values but the arm has n_links={n} links")
    return out


def _resolve_n_links(n_links, link_lengths, link_masses) -> int:
    if n_links is not None:
        if isinstance(n_links, bool) or not isinstance(n_links, numbers.Integral):
            raise ValueError(f"n_links must be an integer >= 2, got {n_links!r}")
        n_links = int(n_links)
        if n_links < 2:
            raise ValueError(f"n_links must be >= 2, got {n_links}")
        return n_links
    for seq in (link_lengths, link_masses):
        if seq is not None:
            try:
                n = len(seq)
            except TypeError:
                continue
            if n < 2:
                raise ValueError(f"an arm needs at least 2 links, got {n} link values")
            return n
    return DEFAULT_N_LINKS


def _fmt(x: float) -> str:
    return repr(float(x))


def _floats(text: str) -> list[float]:
    return [float(t) for t in text.split()]


def build(link_lengths: Sequence[float] | None = None, link_masses: Sequence[float] | None = None,
          floor_friction: float | None = None, n_links: int | None = None) -> str:
    """MJCF text of a crawler variant.

    Args:
      link_lengths: length (m) of each arm link, shoulder first; default: the
        default arm's 0.20 m shared equally among the links.
      link_masses: mass (kg) of each arm link; default: 0.06 kg shared equally.
      floor_friction: sliding friction coefficient between the arm tip and the
        floor (default model: 1.0). The skids keep theirs (0.05).
      n_links: number of arm links, >= 2; default: the length of
        ``link_lengths`` or ``link_masses``, else 2.

    Returns the model's XML; with every argument left at None, the default file.

    Raises:
      ValueError: naming the bad argument (non-positive, NaN or infinite
        lengths, masses or friction; n_links < 2; lists of the wrong length).
    """
    n = _resolve_n_links(n_links, link_lengths, link_masses)
    lengths = _positive_list("link_lengths", link_lengths, n)
    masses = _positive_list("link_masses", link_masses, n)
    if floor_friction is not None:
        if isinstance(floor_friction, bool) or not isinstance(floor_friction, numbers.Real):
            raise ValueError(f"floor_friction must be a number, got {floor_friction!r}")
        floor_friction = float(floor_friction)
        if not math.isfinite(floor_friction) or floor_friction <= 0.0:
            raise ValueError(f"floor_friction must be positive and finite, got {floor_friction}")

    path = _model_path()
    if lengths is None and masses is None and floor_friction is None and n == DEFAULT_N_LINKS:
        return path.read_text()

    tree = ET.parse(path, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    root = tree.getroot()
    torso = root.find("./worldbody/body[@name='torso']")
    link1 = torso.find("./body[@name='link1']")
    link2 = link1.find("./body[@name='link2']")
    shoulder_joint = link1.find("./joint")
    elbow_joint = link2.find("./joint")
    link_geom = link1.find("./geom")
    tip_geom = link2.find("./geom[@name='tip']")

    # Defaults from the file: total arm length and mass shared equally.
    default_lengths = [_floats(b.find("./geom").get("fromto"))[3] for b in (link1, link2)]
    default_masses = [float(b.find("./geom").get("mass")) for b in (link1, link2)]
    if lengths is None:
        lengths = [sum(default_lengths) / n] * n
    if masses is None:
        masses = [sum(default_masses) / n] * n

    shoulder_range = _floats(shoulder_joint.get("range"))
    elbow_range = [v / (n - 1) for v in _floats(elbow_joint.get("range"))]

    # Rebuild the arm: link1 .. linkN, joints shoulder, elbow, elbow2, ...
    link_pos = link1.get("pos")
    torso.remove(link1)
    joint_names = ["shoulder"] + ["elbow" if k == 1 else f"elbow{k}" for k in range(1, n)]
    parent, pos = torso, link_pos
    for k in range(n):
        body = ET.SubElement(parent, "body", {"name": f"link{k + 1}", "pos": pos})
        joint_range = shoulder_range if k == 0 else elbow_range
        ET.SubElement(body, "joint", {"name": joint_names[k], "type": "hinge", "axis": "0 1 0",
                                      "range": f"{_fmt(joint_range[0])} {_fmt(joint_range[1])}"})
        geom = dict(link_geom.attrib)
        geom.update(name=f"link{k + 1}", fromto=f"0 0 0 {_fmt(lengths[k])} 0 0", mass=_fmt(masses[k]))
        ET.SubElement(body, "geom", geom)
        parent, pos = body, f"{_fmt(lengths[k])} 0 0"
    tip = dict(tip_geom.attrib)
    tip["pos"] = f"{_fmt(lengths[-1])} 0 0"
    ET.SubElement(parent, "geom", tip)

    # Servos: the shoulder's as in the file, every other joint gets the elbow's gains.
    actuator = root.find("./actuator")
    templates = {a.get("joint"): dict(a.attrib) for a in actuator.findall("./position")}
    for a in list(actuator):
        actuator.remove(a)
    for k, name in enumerate(joint_names):
        attrs = dict(templates["shoulder" if k == 0 else "elbow"])
        joint_range = shoulder_range if k == 0 else elbow_range
        attrs.update(name=name, joint=name, ctrlrange=f"{_fmt(joint_range[0])} {_fmt(joint_range[1])}")
        ET.SubElement(actuator, "position", attrs)

    # Home keyframe: root at zero, every arm joint at mid range.
    key = root.find("./keyframe/key[@name='home']")
    home = [0.5 * (shoulder_range[0] + shoulder_range[1])] + [0.5 * (elbow_range[0] + elbow_range[1])] * (n - 1)
    key.set("qpos", " ".join(["0", "0", "0"] + [_fmt(v) for v in home]))
    key.set("ctrl", " ".join(_fmt(v) for v in home))

    if floor_friction is not None:
        pair = root.find("./contact/pair[@name='tip_floor']")
        friction = _floats(pair.get("friction"))
        friction[0] = friction[1] = floor_friction
        pair.set("friction", " ".join(_fmt(v) for v in friction))

    root.insert(0, ET.Comment(
        f" Variant made by crawler_mjcf.builder.build(link_lengths={lengths}, link_masses={masses},"
        f" floor_friction={floor_friction}, n_links={n}). The comments below describe the default"
        f" model; where they disagree with an attribute, the attribute holds. "))
    ET.indent(tree)
    return ET.tostring(root, encoding="unicode")
