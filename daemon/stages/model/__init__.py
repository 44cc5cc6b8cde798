"""The segment model of the seed chapter: LCS builders, static calibration, pose fit and joint angles."""
