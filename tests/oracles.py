"""Pinocchio oracle for URDF trees: ``pinocchio.buildReducedModel`` of the full model.

Independent of racjax's tree reading and reduction: Pinocchio parses the file, every joint not
on the chain is locked at its reference value (given, or multiplier * master + offset for a
``<mimic>`` joint read here with ElementTree, else 0) and Pinocchio lumps the bodies. The
literal state space of eqs. 8-17 is tests/conftest.py's ``oracle`` fixture.
"""

from __future__ import annotations

import importlib.metadata
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np


def example_robot_data() -> Path | None:
    """The robots/ folder of the example-robot-data package, or None when not installed."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        return None
    path = Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots"))
    return path if path.is_dir() else None


def reference_values(text: str, chain: list[str], locked: dict) -> dict:
    """{joint: value} for every non-fixed joint off the chain (URDF mimic rules)."""
    root = ET.fromstring(text)
    joints = {j.get("name"): j for j in root.findall("joint")}
    values: dict = {}

    def value(name):
        if name in values:
            return values[name]
        j = joints[name]
        mimic = j.find("mimic")
        if name in locked:
            v = locked[name]
        elif mimic is not None:
            v = float(mimic.get("multiplier", 1.0)) * value(mimic.get("joint")) + float(
                mimic.get("offset", 0.0)
            )
        else:
            v = 0.0
        values[name] = v
        return v

    for name, j in joints.items():
        if name not in chain and j.get("type") != "fixed":
            value(name)
    return values


class PinChain:
    """The reduced Pinocchio model of a chain; evaluations in racjax's chain order."""

    def __init__(self, text: str, chain: list[str], tip: str, locked: dict | None = None):
        import pinocchio as pin

        self.pin = pin
        full = pin.buildModelFromXML(text)
        values = reference_values(text, chain, locked or {})
        q_ref = pin.neutral(full)
        lock_ids = []
        for j in range(1, full.njoints):
            name = full.names[j]
            if name in chain:
                continue
            lock_ids.append(j)
            jm = full.joints[j]
            v = values.get(name, 0.0)
            if jm.nq == 2:  # continuous: (cos, sin)
                q_ref[jm.idx_q : jm.idx_q + 2] = np.cos(v), np.sin(v)
            elif jm.nq == 1:
                q_ref[jm.idx_q] = v
        self.model = pin.buildReducedModel(full, lock_ids, q_ref)
        self.data = self.model.createData()
        self.chain = chain
        self.fid = self.model.getFrameId(tip)
        names = [self.model.names[j] for j in range(1, self.model.njoints)]
        assert sorted(names) == sorted(chain), (names, chain)
        self.perm = [self.model.joints[self.model.getJointId(n)].idx_v for n in chain]
        self.total_mass = pin.computeTotalMass(self.model)  # the moving bodies, kg

    def q(self, q_chain: np.ndarray) -> np.ndarray:
        qp = np.zeros(self.model.nq)
        for k, name in enumerate(self.chain):
            jm = self.model.joints[self.model.getJointId(name)]
            if jm.nq == 2:
                qp[jm.idx_q : jm.idx_q + 2] = np.cos(q_chain[k]), np.sin(q_chain[k])
            else:
                qp[jm.idx_q] = q_chain[k]
        return qp

    def tip_M_J(self, q_chain: np.ndarray):
        """(tip position (3,), M (N, N), J (3, N)) in chain order, root link frame."""
        pin = self.pin
        qp = self.q(q_chain)
        pin.forwardKinematics(self.model, self.data, qp)
        pin.updateFramePlacements(self.model, self.data)
        r = self.data.oMf[self.fid].translation.copy()
        M = pin.crba(self.model, self.data, qp)
        M = np.triu(M) + np.triu(M, 1).T
        J = pin.computeFrameJacobian(self.model, self.data, qp, self.fid, pin.LOCAL_WORLD_ALIGNED)
        p = self.perm
        return r, M[np.ix_(p, p)], J[:3][:, p]
