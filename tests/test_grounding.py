"""Language grounding: every task instruction names its cubes, the policy's own preprocessor
tells the colours apart, and the grounding heads read exactly the VLM states the action
expert's attention is computed from."""

from __future__ import annotations

import pytest
import torch
from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks
from lerobot.policies.smolvla.smolvlm_with_expert import apply_rope

from policy.smolvla.offline import build_smolvlm_dir, make_random_policy, make_smolvla_config
from policy.train.pretrain.grounding import instructions, prefix, prefix_streams, tokenize
from scenes.tabletop import CUBE_COLORS


@pytest.fixture(scope="module")
def small() -> tuple:
    config = make_smolvla_config(build_smolvlm_dir("small"), "small")
    return make_random_policy(config)


def test_every_instruction_names_the_cubes_of_its_task() -> None:
    which = instructions()
    assert len(which) == 3 * 4 + 6 * 4  # pick_place per colour, stack per ordered pair
    for ins in which:
        pick = CUBE_COLORS[ins.pick]
        assert pick in ins.text
        if ins.place >= 0:
            assert CUBE_COLORS[ins.place] in ins.text and ins.place != ins.pick
        else:
            assert ins.text.split().count(pick) == 1


def test_the_preprocessor_gives_each_colour_its_own_tokens(small: tuple) -> None:
    _, pre, _ = small
    texts = [f"put the {c} cube in the bin" for c in CUBE_COLORS]
    tokens, mask = tokenize(pre, texts)
    assert mask.sum(1).min() >= 6  # at least one token per word
    rows = {tuple(t[m].tolist()) for t, m in zip(tokens, mask, strict=True)}
    assert len(rows) == 3, "two colours tokenize the same"


def test_the_prefix_from_cached_image_embeddings_is_lerobots(small: tuple) -> None:
    policy, pre, _ = small
    torch.manual_seed(0)
    tokens, mask = tokenize(pre, ["stack the red cube on the blue cube", "stack red on blue"])
    pixels = [torch.rand(2, 3, 128, 128) * 2 - 1 for _ in range(2)]
    state = torch.zeros(2, policy.config.max_state_dim)
    with torch.no_grad():
        ref = policy.model.embed_prefix(pixels, [torch.ones(2, dtype=torch.bool)] * 2,
                                        tokens, mask, state=state)  # fmt: skip
        images = [policy.model.vlm_with_expert.embed_image(p) for p in pixels]
        ours = prefix(policy, images, tokens, mask)
    assert not mask.all(), "the test wants one padded instruction"
    for a, b in zip(ours, ref, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        assert torch.allclose(a.float(), b.float(), atol=1e-5)


def test_the_heads_read_what_the_action_expert_attends_to(small: tuple) -> None:
    """The stream captured entering layer k, normed, projected and rotated, is the key the
    prefix fill stores for layer k (the key the expert's cross-attention reads)."""
    policy, pre, _ = small
    torch.manual_seed(0)
    tokens, mask = tokenize(pre, ["put the green cube in the bin", "stack green on red"])
    images = [torch.randn(2, 64, 64) for _ in range(2)]
    layers = (1, 2, 3)
    with torch.no_grad():
        streams = prefix_streams(policy, images, tokens, mask, layers)
        embs, pad, att = prefix(policy, images, tokens, mask)
        position_ids = torch.cumsum(pad, dim=1) - 1
        _, cache = policy.model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=position_ids,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        text = policy.model.vlm_with_expert.get_vlm_model().text_model
        for k, h in zip(layers, streams, strict=True):
            layer = text.layers[k]
            key = layer.self_attn.k_proj(layer.input_layernorm(h))
            key = apply_rope(key.view(*h.shape[:2], -1, layer.self_attn.head_dim), position_ids)
            stored = cache.layers[k].keys.transpose(1, 2)
            assert torch.allclose(key, stored, atol=1e-5), f"layer {k}"
