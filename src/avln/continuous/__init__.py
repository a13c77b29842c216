"""Continuous VLN: a scan-only subgoal module (SGM) predicts where the agent can go before any image is
encoded, so the adaptive encoder only runs on the views that hold a predicted subgoal."""
