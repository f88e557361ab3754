"""Golden files for the DINOv2 backbone (operators/src/vision/dinov2.rs): a tiny randomly
initialised Hugging Face `transformers` Dinov2Model with its image processor, saved the way
`save_pretrained` saves them, a test frame, and the processor's pixel values and the model's
last hidden state for it.

    pip install torch transformers==5.27.1 pillow
    python3 data/golden/make_dino_golden.py

Writes data/golden/dinov2-tiny/{config.json, model.safetensors, preprocessor_config.json,
frame.png, golden.json}. The frame is 24 x 28 so that the processor's center crop (to 24 x 24)
is exercised, and the model's position grid (4 x 4 at image_size 16) is interpolated to the
6 x 6 patch grid of the crop.
"""

import json
import os

import numpy as np
import torch
from PIL import Image
from transformers import BitImageProcessor, Dinov2Config, Dinov2Model

HERE = os.path.dirname(os.path.abspath(__file__))


def frame(width, height):
    rng = np.random.default_rng(7)
    pixels = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    return Image.fromarray(pixels, "RGB")


def save_dinov2():
    out = os.path.join(HERE, "dinov2-tiny")
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0)
    config = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, mlp_ratio=2, patch_size=4, image_size=16, layerscale_value=0.5)
    model = Dinov2Model(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.2)
    model.save_pretrained(out, safe_serialization=True)
    processor = BitImageProcessor(size={"shortest_edge": 24}, crop_size={"height": 24, "width": 24}, do_center_crop=True, do_convert_rgb=True,
                                  image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225])
    processor.save_pretrained(out)
    image = frame(28, 24)
    image.save(os.path.join(out, "frame.png"))
    pixels = processor(images=image, return_tensors="pt")["pixel_values"]
    with torch.no_grad():
        hidden = model(pixel_values=pixels).last_hidden_state
    golden = {
        "transformers": __import__("transformers").__version__,
        "torch": torch.__version__,
        "pixel_values_shape": list(pixels.shape),
        "pixel_values": pixels.flatten().tolist(),
        "last_hidden_state_shape": list(hidden.shape),
        "last_hidden_state": hidden.flatten().tolist(),
    }
    with open(os.path.join(out, "golden.json"), "w") as f:
        json.dump(golden, f)


if __name__ == "__main__":
    save_dinov2()
