"""Limits the paper studies share for their options."""

#: the largest control-cost weight a study accepts (R, r, w): far above any study's
#: (1e-5 to 1e-4), below where the weighted control cost swamps every other term to round-off
MAX_WEIGHT = 1e3
