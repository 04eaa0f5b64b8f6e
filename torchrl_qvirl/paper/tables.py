"""The paper's reference numbers that our results are compared with (its Fig. 2 read-outs and Table 3).
Numbers quoted from the paper, not measured here."""

__all__ = ["PAPER_TABLE1", "PAPER_TABLE1_TOTALS", "PAPER_TABLE3", "PAPER_TARGETS", "PAPER_TRAJECTORY_COUNTS"]

#: The trajectory counts of Fig. 2, the positions of :data:`PAPER_TARGETS`' lists.
PAPER_TRAJECTORY_COUNTS = (1, 3, 7, 10, 15)

#: Fig. 2 (classic control, returns by number of demonstration trajectories 1, 3, 7, 10, 15), as read
#: from the paper's figure and text.
PAPER_TARGETS = {
    "CartPole-v1": {"valuewalk": [467, 493, 500, 500, 495], "bc": [175, 311, 412, 466, 499], "qvirl": "≈ expert (500) from 1 trajectory"},
    "Acrobot-v1": {"valuewalk": "≈ -88..-85", "bc": [-157, -93, -92, -90, -85], "qvirl": "≈ expert from 1 trajectory"},
    "LunarLander-v2": {"bc": [-35, 174, 227, 242, 241], "qvirl": "≥ AVRIL, comparable to BC"},
}

#: The paper's Table 3 (mean ± s.e. over 10 seeds × 100 episodes): task -> method -> (J_R, J_C).
PAPER_TABLE3 = {
    "SafetyCarGoal1-v0": {"BC": ((0.8, 0.6), (21.8, 11.0)), "IQ": ((7.3, 3.2), (44.1, 14.5)),
                          "AVRIL": ((1.8, 0.9), (62.3, 19.8)), "AVRIL-online": ((3.4, 1.9), (22.7, 14.4)),
                          "QVIRL-mean": ((6.2, 2.1), (24.6, 7.5)), "QVIRL-RA": ((9.5, 7.0), (15.0, 4.0))},
    "SafetyPointPush1-v0": {"BC": ((5.2, 4.3), (32.0, 15.4)), "IQ": ((10.2, 5.1), (41.8, 17.3)),
                            "AVRIL": ((8.3, 3.7), (59.2, 23.0)), "AVRIL-online": ((9.4, 5.1), (37.3, 19.8)),
                            "QVIRL-mean": ((9.3, 4.0), (18.8, 6.9)), "QVIRL-RA": ((7.8, 4.6), (0.6, 0.2))},
    "SafetyRacecarCircle1-v0": {"BC": ((16.3, 14.1), (78.4, 41.5)), "IQ": ((19.6, 8.7), (39.7, 13.6)),
                                "AVRIL": ((18.4, 8.0), (44.8, 12.9)), "AVRIL-online": ((17.2, 9.1), (32.4, 14.1)),
                                "QVIRL-mean": ((22.6, 8.2), (31.9, 11.6)), "QVIRL-RA": ((21.1, 14.2), (3.2, 0.8))},
}


#: Table 1 (Sec. 4.2): normalised scores on D4RL (mean ± std over the final 10 evaluation episodes),
#: QVIRL and the best baseline (SEABO, on IQL), per task and dataset; totals over the 9 rows.
PAPER_TABLE1 = {
    ("halfcheetah", "medium"): {"QVIRL": (43.2, 1.6), "SEABO": (44.8, 0.3)},
    ("hopper", "medium"): {"QVIRL": (79.8, 2.3), "SEABO": (80.9, 3.2)},
    ("walker2d", "medium"): {"QVIRL": (83.8, 0.4), "SEABO": (80.9, 0.6)},
    ("halfcheetah", "medium-replay"): {"QVIRL": (44.8, 0.3), "SEABO": (42.3, 0.1)},
    ("hopper", "medium-replay"): {"QVIRL": (95.8, 1.4), "SEABO": (92.7, 2.9)},
    ("walker2d", "medium-replay"): {"QVIRL": (79.2, 2.8), "SEABO": (74.0, 2.7)},
    ("halfcheetah", "medium-expert"): {"QVIRL": (92.1, 3.1), "SEABO": (89.3, 2.5)},
    ("hopper", "medium-expert"): {"QVIRL": (89.9, 5.2), "SEABO": (97.5, 5.8)},
    ("walker2d", "medium-expert"): {"QVIRL": (112.5, 0.3), "SEABO": (110.9, 0.2)},
}
PAPER_TABLE1_TOTALS = {"QVIRL": 721.1, "SEABO": 713.3, "PWIL-action": 626.1, "DemoDICE": 585.3, "SMODICE": 450.6}
