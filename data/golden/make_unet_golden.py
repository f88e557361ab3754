"""Golden file for wksp's conditional U-Net: LeRobot's DiffusionConditionalUnet1d (PyPI
`lerobot`), small, with seeded random weights (GroupNorm affines randomized too), its inputs
and its output.

    pip install torch lerobot   (this script needs only lerobot.policies.diffusion)
    python3 data/golden/make_unet_golden.py data/golden/unet.safetensors

Checked by operators/tests/unet_golden.rs, which loads the state_dict keys as they are.
"""
import sys
from types import SimpleNamespace

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from safetensors.torch import save_file

torch.manual_seed(0)
config = SimpleNamespace(
    diffusion_step_embed_dim=16,
    action_feature=SimpleNamespace(shape=(2,)),
    down_dims=(16, 32, 64),
    kernel_size=5,
    n_groups=8,
    use_film_scale_modulation=True,
)
net = DiffusionConditionalUnet1d(config, global_cond_dim=6).eval()
with torch.no_grad():
    for name, p in net.named_parameters():
        if ".block.1." in name:  # GroupNorm weight and bias: away from 1 and 0
            p.copy_(torch.randn_like(p) * 0.5 + (1.0 if name.endswith("weight") else 0.0))
x = torch.randn(3, 16, 2)
timestep = torch.tensor([0, 17, 99])
cond = torch.randn(3, 6)
with torch.no_grad():
    out = net(x, timestep, global_cond=cond)
tensors = {f"net.{k}": v.contiguous() for k, v in net.state_dict().items()}
tensors.update({"input.x": x, "input.timestep": timestep.to(torch.float32), "input.cond": cond, "output": out.contiguous()})
save_file(tensors, sys.argv[1], metadata={"torch": torch.__version__, "source": "lerobot DiffusionConditionalUnet1d"})
print(f"saved {len(tensors)} tensors; output shape {tuple(out.shape)}")
