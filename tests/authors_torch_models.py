"""PyTorch re-creations of the authors' three policies (film, mlp, cross_attention), written
from their architecture for the parity tests: same module names (so their state_dict keys),
same forward passes (including the FiLM argument swap, the coordinate planes from
``torch.arange`` and the cross-attention loop that feeds every layer the original inputs), any
widths. Imported only by tests that ``pytest.importorskip("torch")`` first."""

from __future__ import annotations

import math

import torch
from torch import nn


def sinusoidal_table(length: int, dim: int) -> torch.Tensor:
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2], table[:, 1::2] = torch.sin(pos * div), torch.cos(pos * div)
    return table[None]


class Positions(nn.Module):
    def __init__(self, dim: int, length: int):
        super().__init__()
        self.register_buffer("pos_enc", sinusoidal_table(length, dim))

    def forward(self, x):
        return x + self.pos_enc[:, :x.size(1)]


class Polar(nn.Module):
    def __init__(self, num_freqs: int):
        super().__init__()
        self.register_buffer("freq_bands", 2.0 ** torch.linspace(0, num_freqs - 1, num_freqs))
        self.out_dim = 2 + 4 * num_freqs

    def forward(self, coords):
        r = coords.norm(dim=-1, keepdim=True)
        theta = torch.atan2(coords[..., 1:2], coords[..., 0:1])
        f = self.freq_bands.reshape(1, 1, -1)
        return torch.cat([r, theta, torch.sin(theta * f), torch.cos(theta * f), torch.sin(r * f),
                          torch.cos(r * f)], -1)


def conv_stage(cin: int, cout: int, k: int, s: int, p: int) -> nn.Sequential:
    """Conv -> ReLU -> GroupNorm(cout // 16): their _conv_layer after replace_bn_with_gn."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, p), nn.ReLU(), nn.GroupNorm(cout // 16, cout))


class Stack(nn.Module):
    def __init__(self, stages):
        super().__init__()
        self.layers = nn.Sequential(*stages)

    def forward(self, x):
        return self.layers(x)


class Affine(nn.Module):
    def forward(self, x, gamma, beta):  # the authors' FiLMTransform parameter order
        return gamma.reshape(x.size(0), x.size(1), 1, 1) * x + beta.reshape(x.size(0), x.size(1), 1, 1)


class FiLMBlock(nn.Module):
    def __init__(self, cin: int, c: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, c, 1, 1, 0)
        self.conv2 = nn.Conv2d(c, c, 3, 1, 1)
        self.norm2 = nn.GroupNorm(c // 16, c)
        self.film_transform = Affine()

    def forward(self, x, beta, gamma):  # called (x, beta, gamma), passes them on positionally
        x = torch.relu(self.conv1(x))
        identity = x
        x = self.film_transform(self.norm2(self.conv2(x)), beta, gamma)
        return torch.relu(x) + identity


class FiLMNet(nn.Module):
    def __init__(self, blocks: int = 8, c: int = 128, d_t: int = 512, widths=(256, 512, 1024, 1024)):
        super().__init__()
        self.blocks, self.c = blocks, c
        self.film_param_generator = nn.Linear(d_t, 2 * blocks * c)
        self.initial_feaure_extrator = Stack([conv_stage(3, c, 5, 2, 2), conv_stage(c, c, 3, 2, 1),
                                              conv_stage(c, c, 3, 2, 1)])
        self.residual_blocks = nn.ModuleList([FiLMBlock(c + 2, c) for _ in range(blocks)])
        ins = (c, *widths[:-1])
        self.intermediate_feature_extractor = Stack([conv_stage(i, o, 3, 2, 1) for i, o in zip(ins, widths)])

    def forward(self, x, text):
        b = x.size(0)
        x = self.initial_feaure_extrator(x)
        film = self.film_param_generator(text).reshape(b, self.blocks, 2, self.c)
        d = x.size(2)
        coords = torch.arange(-1, 1 + 0.00001, 2 / (d - 1))
        coord_x = coords.expand(b, 1, d, d)
        coord_y = coords.reshape(d, 1).expand(b, 1, d, d)
        for i, block in enumerate(self.residual_blocks):
            x = block(torch.cat([x, coord_x, coord_y], 1), film[:, i, 0], film[:, i, 1])
        return self.intermediate_feature_extractor(x)


def _encoder(a: int, heads: int, ff: int, layers: int):
    sa_layer = nn.TransformerEncoderLayer(a, heads, a * ff, activation="gelu", batch_first=True, norm_first=True)
    return sa_layer, nn.TransformerEncoder(sa_layer, layers, enable_nested_tensor=False)


def _decoder(n_in: int, dims) -> nn.Sequential:
    mods, prev = [], n_in
    for i, width in enumerate(dims):
        mods.append(nn.Linear(prev, width))
        if i < len(dims) - 1:
            mods.append(nn.ReLU())
        prev = width
    return nn.Sequential(*mods)


class _Common(nn.Module):
    """Parts every variant declares (used or not): text/vision/coord compress, encoder, decoder, heads."""

    def __init__(self, d_v, d_t, a, layers, heads, ff, context, pred, num_freqs, tokens, dec_dims):
        super().__init__()
        self.context, self.pred = context, pred
        self.coord_embedding = Polar(num_freqs)
        self.coord_compress = nn.Linear(self.coord_embedding.out_dim * context, a)
        self.text_compress = nn.Sequential(nn.Linear(d_t, a), nn.BatchNorm1d(a))
        self.positional_encoding = Positions(a, tokens)
        self.sa_layer, self.sa_encoder = _encoder(a, heads, ff, layers)
        self.mlp_decoder = _decoder(tokens * d_v, dec_dims)
        self.wp_predictor = nn.Linear(dec_dims[-1], 2 * pred)
        self.arrived_predictor = nn.Linear(dec_dims[-1], 1)

    def _fusion(self, a, ff):
        self.linear1, self.bn1 = nn.Linear(a, ff * a), nn.BatchNorm1d(ff * a)
        self.linear2, self.bn2 = nn.Linear(ff * a, a), nn.BatchNorm1d(a)

    def _fuse(self, x):
        x = torch.relu(self.bn1(self.linear1(x).permute(0, 2, 1)).permute(0, 2, 1))
        return self.bn2(self.linear2(x).permute(0, 2, 1)).permute(0, 2, 1)

    def _coord(self, past):
        return self.coord_compress(self.coord_embedding(past).reshape(past.size(0), -1))[:, None]

    def _decode(self, tokens):
        out = self.sa_encoder(self.positional_encoding(tokens))
        z = self.mlp_decoder(out.reshape(tokens.size(0), -1))
        return self.wp_predictor(z).reshape(-1, self.pred, 2), self.arrived_predictor(z).reshape(-1, 1), out


class AuthorsFiLM(_Common):
    def __init__(self, d_v, d_t, a, layers, heads, ff, context, pred, num_freqs=6, dec_dims=(256, 128, 64, 32),
                 blocks=8, channels=128, widths=(256, 512, 1024, 1024), film_feat=4096):
        super().__init__(d_v, d_t, a, layers, heads, ff, context, pred, num_freqs, context + 1, dec_dims)
        self.obsgoal_encoder = FiLMNet(blocks, channels, d_t, widths)
        self.obsgoal_compress = nn.Linear(film_feat, d_v)
        self.vision_compress = nn.Linear(d_v, a)
        self._fusion(a, ff)

    def forward(self, text, obs, image, past):
        cur = self.obsgoal_compress(self.obsgoal_encoder(image, text).flatten(1))[:, None]
        tokens = self._fuse(torch.cat([cur, obs[:, :-1], self.text_compress(text)[:, None]], 1))
        wp, arr, out = self._decode(tokens)
        return wp, arr, out[:, 1:]


class AuthorsMLP(_Common):
    def __init__(self, d_v, d_t, a, layers, heads, ff, context, pred, num_freqs=6, dec_dims=(256, 128, 64, 32)):
        super().__init__(d_v, d_t, a, layers, heads, ff, context, pred, num_freqs, context + 2, dec_dims)
        self.vision_compress = nn.Linear(d_v, a)
        self._fusion(a, ff)

    def forward(self, text, obs, image, past):
        tokens = self._fuse(torch.cat([self.text_compress(text)[:, None], self.vision_compress(obs)], 1))
        wp, arr, out = self._decode(torch.cat([tokens, self._coord(past)], 1))
        return wp, arr, out[:, 1:-1]


class _CrossAttention(nn.Module):
    def __init__(self, a, heads, dropout):
        super().__init__()
        self.attn = nn.MultiheadAttention(a, heads, dropout=dropout)


class _CrossAttentionStack(nn.Module):
    def __init__(self, a, heads, layers, dropout):
        super().__init__()
        self.cross_attention_layers = nn.ModuleList([_CrossAttention(a, heads, dropout) for _ in range(layers)])

    def forward(self, queries, keys):
        for layer in self.cross_attention_layers:  # every layer sees the original inputs
            x, _ = layer.attn(queries, keys, keys)
        return x


class AuthorsCrossAttention(_Common):
    def __init__(self, d_v, d_t, a, layers, heads, ff, context, pred, num_freqs=6, dec_dims=(256, 128, 64, 32)):
        super().__init__(d_v, d_t, a, layers, heads, ff, context, pred, num_freqs, context + 1, dec_dims)
        self.positional_encoding = Positions(a, context + 2)
        self.vision_compress = nn.Sequential(nn.Linear(d_v, a))
        self.ca_encoder = _CrossAttentionStack(a, heads, layers, 0.0)

    def forward(self, text, obs, image, past):
        queries = self.text_compress(text)[None].expand(self.context, -1, -1)
        fused = self.ca_encoder(queries, self.vision_compress(obs).transpose(0, 1)).transpose(0, 1)
        wp, arr, out = self._decode(torch.cat([fused, self._coord(past)], 1))
        return wp, arr, out[:, 1:-1]


def used_parameter_count(model: nn.Module) -> int:
    """Parameters the forward pass reads: all but vision_compress and coord_compress (film only)
    and the sa_layer template TransformerEncoder deep-copies."""
    unused = ("sa_layer.",) + (("vision_compress.", "coord_compress.") if isinstance(model, AuthorsFiLM) else ())
    return sum(p.numel() for name, p in model.named_parameters() if not name.startswith(unused))
