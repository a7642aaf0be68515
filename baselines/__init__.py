"""The paper's baselines on SMILE's data, logs and evaluation: BC, ILEED, COIL (offline), GAIL, RIL-Co (online).

    python -m baselines --algo bc --env HalfCheetah-v4
"""
