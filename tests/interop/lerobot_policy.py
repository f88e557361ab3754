"""A policy wksp exported (`wksp export-policy RUN --lerobot D`) loads in LeRobot and samples
what wksp samples: `DiffusionPolicy.from_pretrained(D)` and the pre- and post-processors load,
and LeRobot's own DDIM loop (`DiffusionModel.conditional_sample`) from the noise and condition
of `D/wksp_reference.safetensors` gives wksp's sample within 1e-4. Then a whole
`select_action` through the processors runs on a raw observation.

Usage (LeRobot from the pinned requirements, in a virtual environment):
    python3 -m venv V && V/bin/pip install -r bench/requirements.txt
    wksp export-policy RUN --lerobot D && V/bin/python tests/interop/lerobot_policy.py D
"""
import sys

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)
from safetensors.torch import load_file


def main():
    root = sys.argv[1]
    policy = DiffusionPolicy.from_pretrained(root).eval()
    reference = load_file(f"{root}/wksp_reference.safetensors")
    with torch.no_grad():
        sample = policy.diffusion.conditional_sample(
            reference["noise"].shape[0], global_cond=reference["global_cond"], noise=reference["noise"].clone()
        )
    worst = (sample - reference["sample"]).abs().max().item()
    print(f"LeRobot's DDIM from wksp's noise: worst absolute difference {worst:.2e} over {sample.numel()} values")
    if not worst < 1e-4:
        sys.exit(f"FAILED: {worst} >= 1e-4")
    pre = PolicyProcessorPipeline.from_pretrained(
        root, "policy_preprocessor.json", to_transition=batch_to_transition, to_output=transition_to_batch
    )
    post = PolicyProcessorPipeline.from_pretrained(
        root,
        "policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    # The processors normalize as wksp does, split into robot and environment state.
    raw = reference["raw_observation"]
    robot = policy.config.input_features["observation.state"].shape[0]
    normalized = pre({"observation.state": raw[:robot], "observation.environment_state": raw[robot:]})
    ours = torch.cat([normalized["observation.state"].flatten(), normalized["observation.environment_state"].flatten()])
    worst = (ours - reference["normalized_observation"]).abs().max().item()
    print(f"normalization: worst absolute difference {worst:.2e} over {ours.numel()} components")
    if not worst < 1e-5:
        sys.exit(f"FAILED: normalization differs by {worst}")
    action = post(reference["sample"][0, :1])
    worst = (action.flatten() - reference["denormalized_action"]).abs().max().item()
    print(f"denormalization: worst absolute difference {worst:.2e}")
    if not worst < 1e-5:
        sys.exit(f"FAILED: denormalization differs by {worst}")
    features = policy.config.input_features
    observation = {key: torch.zeros(feature.shape) for key, feature in features.items()}
    policy.reset()
    action = post(policy.select_action(pre(observation)))
    print(f"ok: select_action through the processors gives an action of shape {tuple(action.shape)}")


if __name__ == "__main__":
    main()
