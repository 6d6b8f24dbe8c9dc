"""Names of the SLAM methods (kept import-free so the command line can list them cheaply)."""

METHODS = ("vorslam", "nn", "jcbb", "fastslam2", "ufastslam", "oracle")
# The methods a user picks on the command line (the oracle needs simulator truth).
USER_METHODS = tuple(m for m in METHODS if m != "oracle")
PARTICLE_METHODS = ("fastslam2", "ufastslam")
