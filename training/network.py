"""SCRIMPNet: observation encoder with LSTM, transformer communication with GRU gating, heads.

Three modules with the boundaries of the ONNX contract (docs/architecture.md), so the exporter can
export each as it is:

=========  ==========================================  ===============================================
module     inputs                                      outputs
=========  ==========================================  ===============================================
encoder    obs (N,8,F,F), vec (N,7), h (N,H), c (N,H)  feat (N,D), h_next (N,H), c_next (N,H)
comm       messages (N,M), agent_index (N,), mask      fused (N,M)
heads      feat, h_next, fused                         logits (N,5), value_ex (N,), value_in (N,),
                                                       blocking (N,) (a probability), message (N,M)
=========  ==========================================  ===============================================

``comm`` also takes a leading world axis, ``(E, N, M)``, so that training attends within each world
only. Sizes follow the paper (docs/method.md) ("paper" preset, about 8.9 M parameters); the "compact" preset keeps the
architecture and shrinks the widths for a 2-core CPU.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn
from torch.nn import functional as F

from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.observation import NUM_CHANNELS, VECTOR_SIZE
from scrimp_runtime.world.rules import NUM_ACTIONS


@dataclass(frozen=True)
class NetworkConfig:
    fov: int = 3
    conv1_channels: int = 128  # first stage of three 2x2 convolutions
    conv2_channels: int = 256  # second stage
    feature_size: int = 512  # conv features (feature_size - vec_features) + vector features
    vec_features: int = 12  # Linear(7 -> 12)
    lstm_size: int = 256
    message_size: int = 512
    attention_heads: int = 8
    head_dim: int = 32  # d_k = d_v
    ffn_size: int = 1024
    head_hidden: int = 512  # Linear(message + lstm + feature -> head_hidden)
    agent_index_table: int = 1024  # rows of the sinusoidal agent-index embedding
    gate_bias: float = 2.0  # GRU gate bias b_g at initialisation

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name == "gate_bias":
                continue
            if not isinstance(value, int) or value < 1:
                raise ScrimpError(f"NetworkConfig.{item.name} must be a positive integer, got {value!r}")
        if self.fov < 3 or self.fov % 2 == 0:
            raise ScrimpError(f"NetworkConfig.fov must be an odd integer >= 3, got {self.fov}")
        if self.vec_features >= self.feature_size:
            raise ScrimpError("NetworkConfig.vec_features must be smaller than feature_size")
        if self.message_size % 2:
            raise ScrimpError("NetworkConfig.message_size must be even (sinusoidal embedding)")

    def as_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, NetworkConfig] = {
    "paper": NetworkConfig(),
    # Same architecture, widths cut so that PPO + imitation make real progress on a 2-core CPU.
    "compact": NetworkConfig(
        conv1_channels=32,
        conv2_channels=64,
        feature_size=128,
        vec_features=12,
        lstm_size=64,
        message_size=64,
        attention_heads=4,
        head_dim=16,
        ffn_size=128,
        head_hidden=128,
    ),
}


def network_config(preset: str, **overrides) -> NetworkConfig:
    if preset not in PRESETS:
        raise ScrimpError(f"unknown network preset {preset!r}; known: {', '.join(PRESETS)}")
    return NetworkConfig(**(PRESETS[preset].as_dict() | overrides))


# ---------------------------------------------------------------------------------------------- encoder
class Encoder(nn.Module):
    """Observation encoder: two conv stages, a 3x3 conv, the vector branch, a residual block, an LSTMCell."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        c1, c2 = config.conv1_channels, config.conv2_channels
        conv_out = config.feature_size - config.vec_features
        self.stage1 = nn.ModuleList([nn.Conv2d(NUM_CHANNELS, c1, 2, 1, 1), nn.Conv2d(c1, c1, 2, 1, 1), nn.Conv2d(c1, c1, 2, 1, 1)])
        self.stage2 = nn.ModuleList([nn.Conv2d(c1, c2, 2, 1, 1), nn.Conv2d(c2, c2, 2, 1, 1), nn.Conv2d(c2, c2, 2, 1, 1)])
        self.conv3 = nn.Conv2d(c2, conv_out, 3, 1, 0)
        self.vector = nn.Linear(VECTOR_SIZE, config.vec_features)
        self.fc2 = nn.Linear(config.feature_size, config.feature_size)
        self.fc3 = nn.Linear(config.feature_size, config.feature_size)
        self.lstm = nn.LSTMCell(config.feature_size, config.lstm_size)

    def forward(self, obs: torch.Tensor, vec: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        x = obs  # (N, 8, F, F)
        for conv in self.stage1:
            x = F.relu(conv(x))  # spatial grows by 1 per 2x2 conv with padding 1
        x = F.max_pool2d(x, 2)
        for conv in self.stage2:
            x = F.relu(conv(x))
        x = F.max_pool2d(x, 2)
        x = F.relu(self.conv3(x))  # (N, D - 12, s, s); s = 1 for F = 3 and 5
        x = torch.amax(x, dim=(2, 3))  # (N, D - 12): any FOV ends in one feature vector
        v = F.relu(self.vector(vec))  # (N, 12)
        x = torch.cat([x, v], dim=1)  # (N, D)
        feat = F.relu(self.fc3(F.relu(self.fc2(x))) + x)  # residual block
        h_next, c_next = self.lstm(feat, (h, c))  # (N, H) each
        return feat, h_next, c_next


# ---------------------------------------------------------------------------------------------- comm
class GRUGate(nn.Module):
    """Gating in place of a residual connection (Parisotto et al. 2020): out = (1 - z) x + z h."""

    def __init__(self, size: int, bias: float) -> None:
        super().__init__()
        self.w_r = nn.Linear(size, size, bias=False)
        self.u_r = nn.Linear(size, size, bias=False)
        self.w_z = nn.Linear(size, size, bias=False)
        self.u_z = nn.Linear(size, size, bias=False)
        self.w_g = nn.Linear(size, size, bias=False)
        self.u_g = nn.Linear(size, size, bias=False)
        self.gate_bias = nn.Parameter(torch.full((size,), float(bias)))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        r = torch.sigmoid(self.w_r(y) + self.u_r(x))
        z = torch.sigmoid(self.w_z(y) + self.u_z(x) - self.gate_bias)
        h = torch.tanh(self.w_g(y) + self.u_g(r * x))
        return (1 - z) * x + z * h


def sinusoidal_table(rows: int, size: int) -> torch.Tensor:
    """The transformer's sinusoidal position table, used here for agent indices: ``(rows, size)``."""
    position = torch.arange(rows, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, size, 2, dtype=torch.float32) * (-math.log(10000.0) / size))
    table = torch.zeros(rows, size)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency)
    return table


class Comm(nn.Module):
    """One pre-LayerNorm transformer block over the agents, GRU-gated, on the previous step's messages.

    ``mask`` (optional, bool ``(..., N, N)``): True where agent i may attend to agent j (local
    communication); every agent always attends to itself.
    """

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        m, inner = config.message_size, config.attention_heads * config.head_dim
        self.heads, self.head_dim = config.attention_heads, config.head_dim
        self.register_buffer("index_table", sinusoidal_table(config.agent_index_table, m), persistent=False)
        self.norm1 = nn.LayerNorm(m)
        self.query = nn.Linear(m, inner, bias=False)
        self.key = nn.Linear(m, inner, bias=False)
        self.value = nn.Linear(m, inner, bias=False)
        self.out = nn.Linear(inner, m, bias=False)
        self.gate1 = GRUGate(m, config.gate_bias)
        self.norm2 = nn.LayerNorm(m)
        self.ffn = nn.Sequential(nn.Linear(m, config.ffn_size), nn.ReLU(), nn.Linear(config.ffn_size, m))
        self.gate2 = GRUGate(m, config.gate_bias)

    def forward(self, messages: torch.Tensor, agent_index: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = messages + self.index_table[agent_index]  # (..., N, M)
        y = self.norm1(x)
        *lead, n, _ = y.shape
        q = self.query(y).reshape(*lead, n, self.heads, self.head_dim).transpose(-2, -3)  # (..., heads, N, dk)
        k = self.key(y).reshape(*lead, n, self.heads, self.head_dim).transpose(-2, -3)
        v = self.value(y).reshape(*lead, n, self.heads, self.head_dim).transpose(-2, -3)
        logits = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim)  # (..., heads, N, N)
        if mask is not None:
            index = torch.arange(n, device=mask.device)
            allowed = mask | (index[:, None] == index[None, :])  # (not torch.eye: ONNX EyeLike has no bool kernel)
            logits = logits.masked_fill(~allowed.unsqueeze(-3), float("-inf"))
        attended = (torch.softmax(logits, dim=-1) @ v).transpose(-2, -3).reshape(*lead, n, -1)  # (..., N, heads*dv)
        x = self.gate1(x, self.out(attended))
        x = self.gate2(x, self.ffn(self.norm2(x)))
        return x  # (..., N, M)


# ---------------------------------------------------------------------------------------------- heads
class Heads(nn.Module):
    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        joint = config.message_size + config.lstm_size + config.feature_size
        self.hidden = nn.Linear(joint, config.head_hidden)
        self.policy = nn.Linear(config.head_hidden, NUM_ACTIONS)
        self.value_ex = nn.Linear(config.head_hidden, 1)
        self.value_in = nn.Linear(config.head_hidden, 1)
        self.blocking = nn.Linear(config.head_hidden, 1)
        self.message = nn.Linear(config.head_hidden, config.message_size)

    def forward(self, feat: torch.Tensor, h_next: torch.Tensor, fused: torch.Tensor):
        x = F.relu(self.hidden(torch.cat([fused, h_next, feat], dim=-1)))  # (N, head_hidden)
        return (
            self.policy(x),  # logits (N, 5)
            self.value_ex(x).squeeze(-1),  # (N,)
            self.value_in(x).squeeze(-1),  # (N,)
            torch.sigmoid(self.blocking(x)).squeeze(-1),  # (N,) probability of blocking
            self.message(x),  # (N, M): the message for the next step
        )


class SCRIMPNet(nn.Module):
    """The whole network; ``step`` runs one decision step of a batch of worlds."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.comm = Comm(config)
        self.heads = Heads(config)

    def value_parameters(self) -> list[nn.Parameter]:
        """The two value heads' weights (``heads.value_ex``, ``heads.value_in``): all that a value-only run trains."""
        return [*self.heads.value_ex.parameters(), *self.heads.value_in.parameters()]

    def initial_state(self, num_agents: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Zero LSTM state and zero messages for ``num_agents`` agents."""
        c = self.config
        return torch.zeros(num_agents, c.lstm_size), torch.zeros(num_agents, c.lstm_size), torch.zeros(num_agents, c.message_size)

    def step(self, obs, vec, h, c, messages, agent_index, team_size: int, mask=None):
        """One step for ``E`` worlds of ``team_size`` agents each, agents flattened world-major.

        Returns ``logits, value_ex, value_in, blocking, message, h_next, c_next, feat, fused``.
        """
        feat, h_next, c_next = self.encoder(obs, vec, h, c)
        total = messages.shape[0]
        worlds = total // team_size
        fused = self.comm(
            messages.reshape(worlds, team_size, -1),
            agent_index.reshape(worlds, team_size),
            None if mask is None else mask.reshape(worlds, team_size, team_size),
        ).reshape(total, -1)
        logits, value_ex, value_in, blocking, message = self.heads(feat, h_next, fused)
        return logits, value_ex, value_in, blocking, message, h_next, c_next, feat, fused


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
