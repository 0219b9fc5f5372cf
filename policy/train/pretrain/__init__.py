"""Pretraining a `small` SmolVLA offline, on labelled sim renders, before `lerobot-train`:
`vision` teaches the vision encoder where the cubes are, `grounding` teaches the VLM layers
which cube an instruction names. `smolvla-playground pretrain` runs both."""
