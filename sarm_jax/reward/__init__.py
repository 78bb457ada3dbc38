"""Reward models: SARM (stage + subtask models with twin heads) and the ReWiND baseline, their
learners, the training loop and its evaluators (`evaluators/`), prediction and whole-dataset
progress labelling."""
