"""Mocap readers (BVH, ASF/AMC, CMU expmap) and retargeting onto the body model.

Every reader returns a :class:`MocapClip` in one world convention: metres, Z up
(see :mod:`closecap.mocap.clip`).
"""

from closecap.mocap.asfamc import load_asf_amc
from closecap.mocap.bvh import load_bvh
from closecap.mocap.clip import MocapClip
from closecap.mocap.expmap import load_expmap

__all__ = ["MocapClip", "load_asf_amc", "load_bvh", "load_expmap"]
