"""What a pair's change detection says of each keypoint, as small integers in the kernel's
arrays and as the text cd_feature_votes holds (the contract other tools read)."""

from __future__ import annotations

import enum

import numpy as np


class KeypointState(enum.IntEnum):
    """A keypoint's verdict in one pair (uint8 arrays; text only where written: STATE_NAMES)."""

    IGNORED = 0
    CHANGED = 1
    UNCHANGED = 2


class IgnoredBecause(enum.IntEnum):
    """Why a keypoint was ignored (uint8 arrays; text only where written: REASON_NAMES)."""

    JUDGED = 0  # not ignored
    OUTSIDE = 1
    HIDDEN = 2
    EXCLUDED = 3
    TOO_CLOSE = 4
    NO_3D_POINT = 5
    OBLIQUE = 6  # a rejected pair's probe: the point seen from too far round (pose_probe.py)


#: The text of each state and reason, as cd_feature_votes holds them (indexed by the enums).
STATE_NAMES = np.array(["ignored", "changed", "unchanged"], dtype=object)
REASON_NAMES = np.array([None, "outside common area", "excluded class in the other image", "excluded class",
                         "too close", "no 3D point", "oblique view"], dtype=object)
CHANGED, UNCHANGED, IGNORED = KeypointState.CHANGED, KeypointState.UNCHANGED, KeypointState.IGNORED
