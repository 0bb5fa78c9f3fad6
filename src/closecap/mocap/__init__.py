"""Mocap readers (BVH, ASF/AMC, CMU expmap) and retargeting onto the body model.

Every reader returns a :class:`MocapClip` in one world convention: metres, Z up
(see :mod:`closecap.mocap.clip`). :func:`retarget` fits a body model to a clip
and gives a :class:`BodyMotion`; :func:`load_clip_motion` and
:func:`load_salsa_pair` do both in one call (with a result cache).
"""

from closecap.mocap.asfamc import load_asf_amc
from closecap.mocap.bvh import load_bvh
from closecap.mocap.clip import MocapClip
from closecap.mocap.expmap import load_expmap
from closecap.mocap.retarget import BodyMotion, load_motion, retarget, save_motion
from closecap.mocap.sources import load_clip, load_clip_motion, load_salsa_pair, salsa_clips

__all__ = [
    "BodyMotion",
    "MocapClip",
    "load_asf_amc",
    "load_bvh",
    "load_clip",
    "load_clip_motion",
    "load_expmap",
    "load_motion",
    "load_salsa_pair",
    "retarget",
    "salsa_clips",
    "save_motion",
]
