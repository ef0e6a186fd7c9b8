"""The paper's reported numbers (Goo & Niekum, ICRA 2019; REFERENCE §1), printed beside ours."""

# Table I, mIoU: panel -> row -> (classifier, meta-learning)
TABLE1 = {
    "a": {"same_task": (0.4820, 0.8479), "unseen_task": (0.4514, 0.6944)},
    "b": {"same_task": (0.7410, 0.7852), "unseen_task": (0.6512, 0.7189)},
    "c": {
        "same_task": (0.7418, 0.7867),
        "unseen_task": (0.6749, 0.7015),
        "bad_policy_arm": (0.5432, 0.6337),
        "three_joint_arm": (0.5218, 0.6161),
    },
    # panel D (ActivityNet): val and meta-test mIoU / accuracy, RNN classifier vs Reptile
    "d": {
        "miou_val": (0.2121, 0.3585),
        "miou_meta_test": (0.2245, 0.2883),
        "acc_val": (0.2266, 0.4894),
        "acc_meta_test": (0.2428, 0.4077),
    },
}

# Table II: PPO success rate over 300 trials, reward source -> (orange, green)
TABLE2 = {
    "gt_reward": (0.9600, 0.9833),
    "localizer": (0.8533, 0.6800),
    "gt_segmentation": (0.7867, 0.8300),
    "single_demo": (0.04, 0.07),
    "unsegmented": (0.0, 0.0),
}
