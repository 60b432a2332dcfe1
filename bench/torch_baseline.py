#!/usr/bin/env python3
"""PyTorch baseline of covar's `bench` model (configs/model/bench.toml), the reference that the
C++ implementation is measured against (issue 9, docs/performance.md).

The model mirrors model/covar.cpp module for module: the same parameter names (safetensors
round-trip with covar checkpoints), shapes and count, and the same matrix products, so the
per-sample training FLOPs equal `covar plan`'s analytic count. It is written as a PyTorch 1.13
user would write it on CPU: fused ops where 1.13 has them (F.layer_norm, F.gelu(approximate=
'tanh'), F.mish, F.group_norm, torch.addcmul, torch.baddbmm with the softmax scale and the key
mask folded in), attention batched over (groups x heads) with bmm + softmax (1.13 has no
scaled_dot_product_attention).

Measures, like bench/bench_model.cpp:
  * a training step at batch B (default 8): zero_grad, forward of the multi-modal
    rectified-flow loss (video + action MSE, logit-normal timesteps with the resolution
    shift, 10% text dropout), backward, torch.optim.AdamW step; 3 warm-up steps, then
    --steps timed steps (median/min/max, with the forward/backward/optimizer split);
  * 30-step Euler sampling at B=1 under torch.no_grad(), classifier-free guidance as covar's
    SampleConfig defaults (scale 1 = the conditional pass only); 1 warm-up, --sample-runs runs.

Run it with Debian's Python, the only one that has torch here:

  /usr/bin/python3 bench/torch_baseline.py --threads 1 [--json FILE]

PyTorch is measured at its best, as a user who tunes it would run it (issue 17 item 1). With
--settings best (the default) the script first tries every combination of
  * the OpenBLAS builds installed (openblas-openmp: one libgomp pool shared with PyTorch;
    openblas-pthread: its own pool), each loaded as a pair (libblas and liblapack from the same
    directory, via LD_LIBRARY_PATH; a mixed pair is reported);
  * OMP_WAIT_POLICY active, passive and unset;
  * OPENBLAS_CORETYPE as this environment sets it, and unset (OpenBLAS then picks the kernel for
    this CPU; the environment's Haswell override halves SGEMM on AVX-512 machines);
in a short probe each (--probe-steps training steps, 2 sampling runs, one child process per
combination), prints them all, and then measures the fastest combination for training and the
fastest for sampling with the full --steps and --sample-runs. --settings fixed measures the one
combination given by --wait-policy, --coretype and --blas-dir.

Each measurement re-executes the script (before importing torch) with OMP_NUM_THREADS=T,
OPENBLAS_NUM_THREADS=T, the wait policy, the core type, the BLAS directory and glibc's
malloc tunables (--malloc; PERF-NOTES).
"""

import argparse
import json
import math
import os
import re
import resource
import statistics
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CONFIG = os.path.join(REPO, "configs", "model", "bench.toml")
DEFAULT_COVAR = os.path.join(REPO, "build", "apps", "covar")
REEXEC_MARK = "COVAR_TORCH_BASELINE_REEXEC"
# Debian's OpenBLAS packages install beside the reference BLAS without necessarily being the
# selected alternative; libopenblas0-openmp shares libgomp's thread pool with PyTorch.
# glibc malloc tunables (read at process start): "hugetlb" is PERF-NOTES' fix for the page faults
# of large attention buffers; "covar" adds what covar's own tune_allocator() does with mallopt
# (core/parallel.cpp: mmap only above 1 GiB, never trim, 64 MiB top pad), so both sides keep
# their freed activations in the heap; "system" leaves malloc alone. Tunables already present in
# GLIBC_TUNABLES are kept as they are.
MALLOC_TUNINGS = {
    "hugetlb": ["glibc.malloc.hugetlb=1"],
    "covar": ["glibc.malloc.hugetlb=1", "glibc.malloc.mmap_threshold=1073741824",
              "glibc.malloc.trim_threshold=1099511627776", "glibc.malloc.top_pad=67108864"],
    "system": [],
}
OPENBLAS_DIRS = ["/usr/lib/x86_64-linux-gnu/openblas-openmp", "/usr/lib/x86_64-linux-gnu/openblas-pthread"]


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=DEFAULT_CONFIG, help="model TOML (a [model] table); default %(default)s")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    p.add_argument("--batch", type=int, default=8, help="training batch (default 8)")
    p.add_argument("--steps", type=int, default=10, help="timed training steps (default 10)")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up training steps (default 3)")
    p.add_argument("--sample-runs", type=int, default=5, help="timed sampling runs (default 5)")
    p.add_argument("--sample-steps", type=int, default=30, help="Euler steps per sampling run (default 30)")
    p.add_argument("--cfg-video", type=float, default=None, help="CFG scale, video (default: [sample] or 1)")
    p.add_argument("--cfg-action", type=float, default=None, help="CFG scale, actions (default: [sample] or 1)")
    p.add_argument("--skip-sample", action="store_true", help="measure the training step only")
    p.add_argument("--skip-train", action="store_true", help="measure sampling only")
    p.add_argument("--train-flops-per-sample", type=float, default=None,
                   help="FLOPs of one training sample for GFLOP/s (default: the count of covar's "
                        "model/plan.cpp, checked against `covar plan` when the binary exists)")
    p.add_argument("--covar", default=DEFAULT_COVAR, help="covar binary for `covar plan` (default %(default)s)")
    p.add_argument("--json", metavar="FILE", help="write the results as a JSON object")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--malloc", choices=sorted(MALLOC_TUNINGS), default="hugetlb",
                   help="glibc malloc tuning: hugetlb (default; glibc.malloc.hugetlb=1), covar "
                        "(also covar's own mallopt settings: no trimming, no mmap below 1 GiB), "
                        "system (none)")
    p.add_argument("--blas-dir", metavar="DIR",
                   help="directory with an OpenBLAS libblas.so.3 to load instead of the system's "
                        "(default: the first of %s that exists, when the system libblas is the "
                        "reference BLAS)" % ", ".join(OPENBLAS_DIRS))
    p.add_argument("--settings", choices=["best", "fixed"], default="best",
                   help="best (default): try every OpenBLAS build x wait policy x core type and "
                        "measure the fastest; fixed: the one given by the next three options")
    p.add_argument("--wait-policy", choices=["active", "passive", "unset"], default="active",
                   help="OMP_WAIT_POLICY with --settings fixed (default %(default)s)")
    p.add_argument("--coretype", choices=["env", "native"], default="native",
                   help="OPENBLAS_CORETYPE with --settings fixed: env keeps this environment's, "
                        "native unsets it (default %(default)s)")
    p.add_argument("--autocast", choices=["off", "bf16"], default="off",
                   help="bf16: forward and loss under torch.autocast(\"cpu\", dtype=torch.bfloat16), "
                        "PyTorch's mixed precision (the backward follows it); default off")
    p.add_argument("--probe-steps", type=int, default=4,
                   help="timed training steps of each combination's probe (default %(default)s)")
    p.add_argument("--check-names", metavar="SAFETENSORS",
                   help="compare parameter names and shapes with a covar model.safetensors "
                        "(built from --config, e.g. that run's config.toml) and exit")
    p.add_argument("--count-flops", action="store_true",
                   help="count the matrix-product FLOPs this model really performs in one "
                        "forward+backward and compare them with covar's count, then exit")
    return p.parse_args(argv)


# ---- environment: decided before torch is imported ---------------------------------------------

def reference_blas_selected():
    real = os.path.realpath("/usr/lib/x86_64-linux-gnu/libblas.so.3")
    return os.path.basename(os.path.dirname(real)) == "blas"  # Debian's netlib libblas3


def installed_openblas():
    return [d for d in OPENBLAS_DIRS
            if all(os.path.exists(os.path.join(d, f)) for f in ("libblas.so.3", "liblapack.so.3"))]


def wanted_env(args):
    env = dict(os.environ)
    t = str(args.threads)
    env["OMP_NUM_THREADS"] = t
    env.pop("OMP_WAIT_POLICY", None)
    if args.wait_policy != "unset":
        env["OMP_WAIT_POLICY"] = args.wait_policy
    if args.coretype == "native":
        env.pop("OPENBLAS_CORETYPE", None)
    env["OPENBLAS_NUM_THREADS"] = t  # the pthread build's own pool; the OpenMP build follows OMP
    tun = env.get("GLIBC_TUNABLES", "")
    add = [kv for kv in MALLOC_TUNINGS[args.malloc] if kv.split("=")[0] not in tun]
    if add:
        env["GLIBC_TUNABLES"] = ":".join(([tun] if tun else []) + add)
    blas = args.blas_dir
    if blas is None:
        blas = next(iter(installed_openblas()), None)
    if blas:
        blas = os.path.abspath(blas)
        paths = [x for x in env.get("LD_LIBRARY_PATH", "").split(":") if x]
        if blas not in paths:
            env["LD_LIBRARY_PATH"] = ":".join([blas] + paths)
    return env


def python_with_torch():
    import importlib.util
    if importlib.util.find_spec("torch") is not None:
        return sys.executable
    if os.path.exists("/usr/bin/python3"):
        return "/usr/bin/python3"
    sys.exit("torch_baseline: this Python has no torch and /usr/bin/python3 does not exist")


def maybe_reexec(args, argv):
    """glibc tunables, LD_LIBRARY_PATH and the OpenMP settings are read at process start or
    library load: re-execute once with them in place."""
    if os.environ.get(REEXEC_MARK) == "1":
        return
    env = wanted_env(args)
    env[REEXEC_MARK] = "1"
    exe = python_with_torch()
    os.execve(exe, [exe, os.path.abspath(__file__)] + argv, env)


# ---- config -----------------------------------------------------------------------------------

def load_config(path):
    """ModelConfig / FlowConfig / SampleConfig with covar's defaults (model/covar.h, model/flow.h,
    model/text.h, model/heads.h), overridden by the TOML's [model], [flow], [sample]."""
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        import tomli as tomllib
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    m = dict(frames=8, channels=3, height=32, width=32, patch=4, latent_input=False, hidden=128,
             depth=4, heads=4, mlp_ratio=4.0, qk_norm=True, rope_theta=10000.0, with_action=True,
             action_steps=16, action_dim=7, action_hidden=128, action_heads=4, coupling="bridge",
             action_head="unet", resnet_blocks=2, freq_dim=256)
    unet = dict(dims=[64, 128], kernel=5, groups=8)
    text = dict(encoder="learned", tokens=16, width=64, depth=2, heads=4, vocab_size=512,
                mlp_ratio=4.0, input_width=0)
    src = dict(doc.get("model", {}))
    unet.update(src.pop("unet", {}))
    text.update(src.pop("text", {}))
    for k, v in src.items():
        if k not in m:
            sys.exit(f"torch_baseline: {path}: unknown key model.{k}")
        m[k] = v
    m["unet"], m["text"] = unet, text
    flow = dict(timestep_sampling="logit_normal", logit_mean=0.0, logit_std=1.0, shift=True,
                shift_base_tokens=1024.0, shift_base_frames=1.0, shift_scale=1.0,
                video_weight=1.0, action_weight=1.0, text_dropout=0.1)
    flow.update(doc.get("flow", {}))
    sample = dict(steps=30, cfg_video=1.0, cfg_action=1.0)
    sample.update(doc.get("sample", {}))
    # What this baseline mirrors; the ablations' couplings and heads are not ported.
    need = {"coupling": "bridge", "action_head": "unet", "with_action": True, "latent_input": False}
    for k, v in need.items():
        if m[k] != v:
            sys.exit(f"torch_baseline: {path}: model.{k} = {m[k]!r} is not ported (only {v!r})")
    if text["encoder"] != "learned":
        sys.exit(f"torch_baseline: {path}: model.text.encoder = {text['encoder']!r} is not ported")
    return m, flow, sample


def shift_ratio(flow, m):
    if not flow["shift"]:
        return 1.0
    S = (m["height"] // m["patch"]) * (m["width"] // m["patch"])
    return (math.sqrt(S / flow["shift_base_tokens"]) * math.sqrt(m["frames"] / flow["shift_base_frames"])
            * flow["shift_scale"])


def shift_timestep(t, r):
    return r * t / (1.0 + (r - 1.0) * t)


# ---- covar's analytic FLOP count (a port of model/plan.cpp, bridge + unet + learned text) ------

def covar_flops_per_sample(m):
    c = {"fwd": 0.0, "bwd": 0.0}

    def lin(rows, i, o, dx=True):
        f = 2.0 * rows * i * o
        c["fwd"] += f
        c["bwd"] += 2 * f if dx else f

    def att(groups, nq, nk, C):
        c["fwd"] += 4.0 * groups * nq * nk * C
        c["bwd"] += 8.0 * groups * nq * nk * C

    def self_attn(rows, C, groups, length):
        lin(rows, C, 3 * C)
        att(groups, length, length, C)
        lin(rows, C, C)

    def cross_attn(rows_q, C, rows_c, Cc, nq, nk, groups):
        lin(rows_q, C, C)
        lin(rows_c, Cc, 2 * C)
        att(groups, nq, nk, C)
        lin(rows_q, C, C)

    def mlp(rows, C, hidden):
        lin(rows, C, hidden)
        lin(rows, hidden, C)

    def conv(cin, cout, k, tout, dx=True):
        lin(tout, cin * k, cout, dx)

    def timestep(C, freq):
        lin(2, freq, C, False)
        lin(2, C, C)
        lin(2, C, 6 * C)

    def resblock(cin, cout, cond, k, length):
        conv(cin, cout, k, length)
        conv(cout, cout, k, length)
        lin(1, cond, 2 * cout)
        if cin != cout:
            conv(cin, cout, 1, length)

    t = m["text"]
    Lt, Ct = t["tokens"], t["width"]
    for _ in range(t["depth"]):
        self_attn(Lt, Ct, 1, Lt)
        mlp(Lt, Ct, int(Ct * t["mlp_ratio"]))
    S = (m["height"] // m["patch"]) * (m["width"] // m["patch"])
    F_, C, P = m["frames"], m["hidden"], m["channels"] * m["patch"] ** 2
    N = F_ * S
    hid = int(C * m["mlp_ratio"])
    lin(N, P, C, False)
    timestep(C, m["freq_dim"])
    for _ in range(m["depth"]):
        self_attn(N, C, F_, S)
        self_attn(N, C, S, F_)
        cross_attn(N, C, Lt, Ct, N, Lt, 1)
        mlp(N, C, hid)
    lin(N, C, P)
    Ta, Ca, L = m["action_steps"], m["action_hidden"], m["action_dim"]
    ahid = int(Ca * m["mlp_ratio"])
    lin(Ta, L, Ca, False)
    lin(Ta, Ca, Ca)
    timestep(Ca, m["freq_dim"])
    for _ in range(m["depth"]):
        lin(N, C, 3 * C)
        lin(Ta, Ca, 3 * C)
        att(1, N + Ta, N + Ta, C)
        lin(N, C, C)
        lin(Ta, C, Ca)
        cross_attn(Ta, Ca, Lt, Ct, Ta, Lt, 1)
        mlp(Ta, Ca, ahid)
    u = m["unet"]
    dims, k = u["dims"], u["kernel"]
    levels = len(dims)
    length, prev = Ta, Ca
    for i in range(levels):
        resblock(prev, dims[i], Ca, k, length)
        resblock(dims[i], dims[i], Ca, k, length)
        if i + 1 < levels:
            lo = math.floor((length + 2 - 3) / 2) + 1
            conv(dims[i], dims[i], 3, lo)
            length = lo
        prev = dims[i]
    resblock(prev, prev, Ca, k, length)
    resblock(prev, prev, Ca, k, length)
    for j in range(levels - 1):
        din, dout = dims[levels - 2 - j], dims[levels - 1 - j]
        resblock(2 * dout, din, Ca, k, length)
        resblock(din, din, Ca, k, length)
        lin(length, din, din * 4)
        length = (length - 1) * 2 - 2 + 4
    conv(dims[0], dims[0], k, length)
    conv(dims[0], L, 1, length)
    return c["fwd"] + c["bwd"], c["fwd"]


# ---- covar plan ---------------------------------------------------------------------------------

def run_covar_plan(covar, config):
    """Parameter counts per component and the training FLOPs per sample that `covar plan` prints;
    None when the binary is missing."""
    if not (os.path.isfile(covar) and os.access(covar, os.X_OK)):
        return None
    out = subprocess.run([covar, "plan", config], capture_output=True, text=True, timeout=120)
    if out.returncode != 0:
        sys.exit(f"torch_baseline: `{covar} plan {config}` failed: {out.stderr.strip()}")
    params, flops, section = {}, None, None
    for line in out.stdout.splitlines():
        if line and not line.startswith(" "):
            section = line.strip()
            continue
        if section == "parameters":
            mm = re.match(r"^\s+(\w+)\s+(\d+)\s+\(", line)
            if mm:
                params[mm.group(1)] = int(mm.group(2))
        mm = re.search(r"co-generation model\s+([\d.]+)\s*([KMGT]?)FLOP", line)
        if mm:
            flops = float(mm.group(1)) * {"": 1, "K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}[mm.group(2)]
    return {"params": params, "train_flops_per_sample": flops, "text": out.stdout}


def component_of(name):  # model/covar.cpp component_of
    for prefix, comp in (("text.", "text"), ("video.", "video"), ("bridge.", "coupling"),
                         ("head.", "head"), ("refine.", "refine")):
        if name.startswith(prefix):
            return comp
    return "action"


# ---- the model (imports torch; only after maybe_reexec) ---------------------------------------

def build_torch_model_code():
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    def sdpa(q, k, v, bias=None):
        """q (G, H, nq, D), k, v (G, H, nk, D); bias None or additive (G, 1, 1, nk) (0 / -inf key
        mask). Batched over G*H with bmm; scale and mask folded into one baddbmm."""
        G, H, nq, D = q.shape
        nk = k.shape[2]
        q3 = q.reshape(G * H, nq, D)
        kt = k.reshape(G * H, nk, D).transpose(1, 2)
        v3 = v.reshape(G * H, nk, D)
        if bias is None:
            s = torch.baddbmm(q3.new_empty(1, 1, 1), q3, kt, beta=0.0, alpha=D ** -0.5)
        else:
            b = bias.expand(G, H, 1, nk).reshape(G * H, 1, nk)
            s = torch.baddbmm(b, q3, kt, alpha=D ** -0.5)
        p = torch.softmax(s, dim=-1)
        return torch.bmm(p, v3).view(G, H, nq, D)

    class RMSNorm(nn.Module):
        def __init__(self, dim, eps=1e-6):
            super().__init__()
            self.eps = eps
            self.weight = nn.Parameter(torch.ones(dim))

        def forward(self, x):
            return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight

    def rope(x, freqs):
        """Interleaved pairs (x[2i], x[2i+1]) rotated by pos * theta^(-2i/D): x (G, n, H, D),
        freqs complex (n, 1, D/2)."""
        xc = torch.view_as_complex(x.contiguous().unflatten(-1, (-1, 2)))
        return torch.view_as_real(xc * freqs).flatten(-2)

    class SelfAttention(nn.Module):
        def __init__(self, dim, heads, qk_norm):
            super().__init__()
            self.heads, self.head_dim = heads, dim // heads
            self.qkv = nn.Linear(dim, 3 * dim)
            if qk_norm:
                self.q_norm = RMSNorm(self.head_dim)
                self.k_norm = RMSNorm(self.head_dim)
            self.qk_norm = qk_norm
            self.proj = nn.Linear(dim, dim)

        def forward(self, x, freqs=None, bias=None):  # x (G, n, C)
            G, n, C = x.shape
            q, k, v = self.qkv(x).view(G, n, 3, self.heads, self.head_dim).unbind(2)
            if self.qk_norm:
                q, k = self.q_norm(q), self.k_norm(k)
            if freqs is not None:
                q, k = rope(q, freqs), rope(k, freqs)
            o = sdpa(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), bias)
            return self.proj(o.transpose(1, 2).reshape(G, n, C))

    class CrossAttention(nn.Module):
        def __init__(self, dim, context_dim, heads):
            super().__init__()
            self.heads, self.head_dim = heads, dim // heads
            self.q_linear = nn.Linear(dim, dim)
            self.kv_linear = nn.Linear(context_dim, 2 * dim)
            self.proj = nn.Linear(dim, dim)

        def forward(self, x, ctx, bias):  # x (B, n, C), ctx (B, m, Cc), bias (B, 1, 1, m)
            B, n, C = x.shape
            m = ctx.shape[1]
            q = self.q_linear(x).view(B, n, self.heads, self.head_dim).transpose(1, 2)
            k, v = self.kv_linear(ctx).view(B, m, 2, self.heads, self.head_dim).unbind(2)
            o = sdpa(q, k.transpose(1, 2), v.transpose(1, 2), bias)
            return self.proj(o.transpose(1, 2).reshape(B, n, C))

    class Bridge(nn.Module):
        """Bridge Attention (model/attention.h JointAttention): separate Q, K, V (with their own
        qk-norms) for video and action tokens, attention over the concatenation, separate output
        projections; the video-side residual gate starts at zero."""

        def __init__(self, dim, dim_a, heads):
            super().__init__()
            self.heads, self.head_dim = heads, dim // heads
            self.qkv_video = nn.Linear(dim, 3 * dim)
            self.qkv_action = nn.Linear(dim_a, 3 * dim)
            self.q_norm_video = RMSNorm(self.head_dim)
            self.k_norm_video = RMSNorm(self.head_dim)
            self.q_norm_action = RMSNorm(self.head_dim)
            self.k_norm_action = RMSNorm(self.head_dim)
            self.proj_video = nn.Linear(dim, dim)
            self.proj_action = nn.Linear(dim, dim_a)
            self.gate_video = nn.Parameter(torch.zeros(dim))

        def forward(self, hv, ha):  # hv (B, N, C), ha (B, T, Ca)
            B, N, C = hv.shape
            T = ha.shape[1]
            qv, kv, vv = self.qkv_video(hv).view(B, N, 3, self.heads, self.head_dim).unbind(2)
            qa, ka, va = self.qkv_action(ha).view(B, T, 3, self.heads, self.head_dim).unbind(2)
            q = torch.cat([self.q_norm_video(qv), self.q_norm_action(qa)], 1).transpose(1, 2)
            k = torch.cat([self.k_norm_video(kv), self.k_norm_action(ka)], 1).transpose(1, 2)
            v = torch.cat([vv, va], 1).transpose(1, 2)
            o = sdpa(q, k, v).transpose(1, 2).reshape(B, N + T, C)
            return self.proj_video(o[:, :N]), self.proj_action(o[:, N:])

    class Mlp(nn.Module):
        def __init__(self, dim, hidden):
            super().__init__()
            self.fc1 = nn.Linear(dim, hidden)
            self.fc2 = nn.Linear(hidden, dim)

        def forward(self, x):
            return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))

    class TimestepEmbedder(nn.Module):
        def __init__(self, dim, freq_dim):
            super().__init__()
            self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
            half = freq_dim // 2
            self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half).float(),
                                 persistent=False)
            self.freq_dim = freq_dim

        def forward(self, t):  # t (n) in [0, 1], fed as t * 1000 like Open-Sora
            a = (t * 1000.0)[:, None] * self.freqs[None]
            emb = torch.cat([torch.cos(a), torch.sin(a)], -1)
            if self.freq_dim % 2:
                emb = F.pad(emb, (0, 1))
            return self.mlp(emb)

    def modulated_norm(x, shift, scale1p):
        """adaLN: LayerNorm(x) (no affine, eps 1e-6) * (1 + scale) + shift."""
        return torch.addcmul(shift, F.layer_norm(x, (x.shape[-1],), eps=1e-6), scale1p)

    class VideoBlock(nn.Module):
        def __init__(self, C, Ct, heads, mlp_hidden, qk_norm):
            super().__init__()
            self.scale_shift_table = nn.Parameter(torch.zeros(6, C))
            self.attn_spatial = SelfAttention(C, heads, qk_norm)
            self.attn_temporal = SelfAttention(C, heads, qk_norm)
            self.cross_attn = CrossAttention(C, Ct, heads)
            self.mlp = Mlp(C, mlp_hidden)

    class ActionBlock(nn.Module):
        def __init__(self, C, Ct, heads, mlp_hidden):
            super().__init__()
            self.scale_shift_table = nn.Parameter(torch.zeros(6, C))
            self.cross_attn = CrossAttention(C, Ct, heads)
            self.mlp = Mlp(C, mlp_hidden)

    class FinalLayer(nn.Module):
        def __init__(self, C, out=None):
            super().__init__()
            self.scale_shift_table = nn.Parameter(torch.zeros(2, C))
            if out is not None:
                self.linear = nn.Linear(C, out)

    class XEmbedder(nn.Module):
        def __init__(self, P, C):
            super().__init__()
            self.proj = nn.Linear(P, C)

    class ActionEncoder(nn.Module):
        def __init__(self, L, C):
            super().__init__()
            self.fc1 = nn.Linear(L, C)
            self.fc2 = nn.Linear(C, C)

        def forward(self, a):
            return self.fc2(F.silu(self.fc1(a)))

    def spatial_pos_embed(gh, gw, C):  # fixed 2D sin-cos (S, C), model/covar.cpp
        q = C // 4
        f = torch.pow(10000.0, -torch.arange(q, dtype=torch.float64) / q)
        y = torch.arange(gh, dtype=torch.float64)[:, None, None] * f
        x = torch.arange(gw, dtype=torch.float64)[None, :, None] * f
        pe = torch.zeros(gh, gw, C, dtype=torch.float64)
        pe[..., 0:q] = torch.sin(y).expand(gh, gw, q)
        pe[..., q:2 * q] = torch.cos(y).expand(gh, gw, q)
        pe[..., 2 * q:3 * q] = torch.sin(x).expand(gh, gw, q)
        pe[..., 3 * q:4 * q] = torch.cos(x).expand(gh, gw, q)
        return pe.reshape(gh * gw, C).float()

    class VideoDiT(nn.Module):
        def __init__(self, m):
            super().__init__()
            C, P = m["hidden"], m["channels"] * m["patch"] ** 2
            Ct = m["text"]["width"]
            self.x_embedder = XEmbedder(P, C)
            self.register_buffer("pos_embed", spatial_pos_embed(m["height"] // m["patch"], m["width"] // m["patch"], C),
                                 persistent=False)
            self.t_embedder = TimestepEmbedder(C, m["freq_dim"])
            self.t_block = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C))
            self.blocks = nn.ModuleList(VideoBlock(C, Ct, m["heads"], int(C * m["mlp_ratio"]), m["qk_norm"])
                                        for _ in range(m["depth"]))
            self.final_layer = FinalLayer(C, P)

    class ActionDiT(nn.Module):
        def __init__(self, m):
            super().__init__()
            C, Ct = m["action_hidden"], m["text"]["width"]
            self.encoder = ActionEncoder(m["action_dim"], C)
            self.pos_embed = nn.Parameter(torch.zeros(m["action_steps"], C))
            self.t_embedder = TimestepEmbedder(C, m["freq_dim"])
            self.t_block = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C))
            self.blocks = nn.ModuleList(ActionBlock(C, Ct, m["action_heads"], int(C * m["mlp_ratio"]))
                                        for _ in range(m["depth"]))
            self.final_layer = FinalLayer(C)

    class TextLayer(nn.Module):
        def __init__(self, C, heads, hidden):
            super().__init__()
            self.norm1 = nn.LayerNorm(C, eps=1e-6)
            self.attn = SelfAttention(C, heads, qk_norm=False)
            self.norm2 = nn.LayerNorm(C, eps=1e-6)
            self.mlp = Mlp(C, hidden)

    class TextEncoder(nn.Module):
        """Learned embeddings + a small pre-norm transformer; a learned null embedding replaces
        a dropped sample's text (CFG)."""

        def __init__(self, t):
            super().__init__()
            C = t["width"]
            self.token_embedding = nn.Embedding(t["vocab_size"], C)
            self.pos_embedding = nn.Parameter(torch.zeros(t["tokens"], C))
            self.layers = nn.ModuleList(TextLayer(C, t["heads"], int(C * t["mlp_ratio"])) for _ in range(t["depth"]))
            self.norm_final = nn.LayerNorm(C, eps=1e-6)
            self.null_embedding = nn.Parameter(torch.zeros(t["tokens"], C))

        def forward(self, ids, mask, drop):  # ids (B, Lt) long, mask (B, Lt) bool, drop (B) bool
            x = self.token_embedding(ids) + self.pos_embedding
            bias = key_bias(mask)
            for layer in self.layers:
                x = x + layer.attn(layer.norm1(x), bias=bias)
                x = x + layer.mlp(layer.norm2(x))
            out = self.norm_final(x)
            out = torch.where(drop[:, None, None], self.null_embedding[None].expand_as(out), out)
            return out, mask | drop[:, None]

    def key_bias(mask):  # (B, m) bool -> additive (B, 1, 1, m)
        return torch.zeros(mask.shape, dtype=torch.float32).masked_fill_(~mask, float("-inf"))[:, None, None, :]

    class Conv1dBlock(nn.Module):
        def __init__(self, cin, cout, k, groups):
            super().__init__()
            self.conv = nn.Conv1d(cin, cout, k, padding=k // 2)
            self.norm = nn.GroupNorm(min(groups, cout), cout, eps=1e-5)

        def forward(self, x):
            # Under torch.autocast (--autocast bf16) the convolution's output is bf16, which
            # PyTorch 1.13's CPU GroupNorm (and mish) rejects: it gets float, as autocast's users do.
            return F.mish(self.norm(self.conv(x).float()))

    class ResBlock1d(nn.Module):
        """Diffusion Policy's ConditionalResidualBlock1D with FiLM from Mish(cond)."""

        def __init__(self, cin, cout, cond_dim, k, groups):
            super().__init__()
            self.cout = cout
            self.block1 = Conv1dBlock(cin, cout, k, groups)
            self.block2 = Conv1dBlock(cout, cout, k, groups)
            self.cond = nn.Linear(cond_dim, 2 * cout)
            self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else None

        def forward(self, x, cond):  # x (B, Cin, T), cond (B, cond_dim)
            film = self.cond(F.mish(cond.float()))  # 1.13 has no bf16 mish on CPU (autocast)
            h = torch.addcmul(film[:, self.cout:, None], film[:, :self.cout, None], self.block1(x))
            return self.block2(h) + (self.residual(x) if self.residual is not None else x)

    class UNet1d(nn.Module):
        def __init__(self, cin, cout, cond_dim, u):
            super().__init__()
            dims, k, g = u["dims"], u["kernel"], u["groups"]
            levels = len(dims)
            self.down = nn.ModuleList()
            prev = cin
            for i in range(levels):
                lv = nn.ModuleDict({"0": ResBlock1d(prev, dims[i], cond_dim, k, g),
                                    "1": ResBlock1d(dims[i], dims[i], cond_dim, k, g)})
                if i + 1 < levels:
                    lv["downsample"] = nn.Conv1d(dims[i], dims[i], 3, stride=2, padding=1)
                self.down.append(lv)
                prev = dims[i]
            self.mid = nn.ModuleList([ResBlock1d(prev, prev, cond_dim, k, g), ResBlock1d(prev, prev, cond_dim, k, g)])
            self.up = nn.ModuleList()
            for j in range(levels - 1):
                din, dout = dims[levels - 2 - j], dims[levels - 1 - j]
                self.up.append(nn.ModuleDict({"0": ResBlock1d(2 * dout, din, cond_dim, k, g),
                                              "1": ResBlock1d(din, din, cond_dim, k, g),
                                              "upsample": nn.ConvTranspose1d(din, din, 4, stride=2, padding=1)}))
            self.final_block = Conv1dBlock(dims[0], dims[0], k, g)
            self.final_conv = nn.Conv1d(dims[0], cout, 1)

        def forward(self, x, cond):
            skips = []
            for lv in self.down:
                x = lv["1"](lv["0"](x, cond), cond)
                skips.append(x)
                if "downsample" in lv:
                    x = lv["downsample"](x)
            x = self.mid[1](self.mid[0](x, cond), cond)
            for j, lv in enumerate(self.up):
                x = torch.cat([x, skips[len(skips) - 1 - j]], 1)
                x = lv["upsample"](lv["1"](lv["0"](x, cond), cond))
            return self.final_conv(self.final_block(x))

    class Head(nn.Module):
        def __init__(self, m):
            super().__init__()
            Ca = m["action_hidden"]
            self.unet = UNet1d(Ca, m["action_dim"], Ca, m["unet"])

    class CoVAR(nn.Module):
        """Video DiT + action DiT coupled by Bridge Attention, UNet1D action head, text encoder.
        Inputs: video tokens (B, F, S, P) with frame 0 clean, actions (B, T, L) with row 0 clean,
        t (B), text ids/mask (B, Lt), drop (B). Returns the velocities (B, F, S, P), (B, T, L)."""

        def __init__(self, m):
            super().__init__()
            self.m = m
            self.text = TextEncoder(m["text"])
            self.video = VideoDiT(m)
            self.action = ActionDiT(m)
            self.bridge = nn.ModuleList(Bridge(m["hidden"], m["action_hidden"], m["heads"]) for _ in range(m["depth"]))
            self.head = Head(m)
            D = m["hidden"] // m["heads"]
            inv = m["rope_theta"] ** (-2.0 * torch.arange(D // 2, dtype=torch.float64) / D)
            ang = torch.arange(m["frames"], dtype=torch.float64)[:, None] * inv[None]
            self.register_buffer("rope_freqs", torch.polar(torch.ones_like(ang), ang).to(torch.complex64)[:, None, :],
                                 persistent=False)  # (F, 1, D/2)

        @staticmethod
        def _rows(mod, B, n):
            """mod (2B, K, C): rows 0..B-1 for t, B..2B-1 for t = 0 -> (B, n, K, C) where token 0
            of each sample (the condition frame / a0) takes the t = 0 row."""
            return torch.cat([mod[B:, None], mod[:B, None].expand(B, n - 1, *mod.shape[1:])], 1)

        def forward(self, video, actions, t, ids, mask, drop):
            m = self.m
            B, F_, S, _ = video.shape
            T = actions.shape[1]
            C, Ca = m["hidden"], m["action_hidden"]
            N = F_ * S
            vid, act = self.video, self.action
            ctx, cmask = self.text(ids, mask, drop)
            cbias = key_bias(cmask)

            tt = torch.cat([t, torch.zeros_like(t)])
            temb = vid.t_embedder(tt)                                    # (2B, C)
            tmod = vid.t_block(temb).view(2 * B, 6, C)
            atemb = act.t_embedder(tt)
            atmod = act.t_block(atemb).view(2 * B, 6, Ca)

            xv = vid.x_embedder.proj(video) + vid.pos_embed            # (B, F, S, C)
            xa = act.encoder(actions) + act.pos_embed                  # (B, T, Ca)

            for vb, ab, br in zip(vid.blocks, act.blocks, self.bridge):
                vm = self._rows(vb.scale_shift_table + tmod, B, F_)[:, :, None]  # (B, F, 1, 6, C)
                sh, sc, g = vm[..., 0, :], 1 + vm[..., 1, :], vm[..., 2, :]
                sh2, sc2, g2 = vm[..., 3, :], 1 + vm[..., 4, :], vm[..., 5, :]
                am = self._rows(ab.scale_shift_table + atmod, B, T)            # (B, T, 6, Ca)
                ash, asc, ag = am[..., 0, :], 1 + am[..., 1, :], am[..., 2, :]
                ash2, asc2, ag2 = am[..., 3, :], 1 + am[..., 4, :], am[..., 5, :]
                # spatial then temporal self-attention, sharing the msa modulation
                h = modulated_norm(xv, sh, sc)
                xv = torch.addcmul(xv, g, vb.attn_spatial(h.view(B * F_, S, C)).view(B, F_, S, C))
                h = modulated_norm(xv, sh, sc).transpose(1, 2).reshape(B * S, F_, C)
                y = vb.attn_temporal(h, freqs=self.rope_freqs).view(B, S, F_, C).transpose(1, 2)
                xv = torch.addcmul(xv, g, y)
                # Bridge Attention
                yv, ya = br(modulated_norm(xv, sh, sc).view(B, N, C), modulated_norm(xa, ash, asc))
                xv = torch.addcmul(xv, br.gate_video, yv.view(B, F_, S, C))
                xa = torch.addcmul(xa, ag, ya)
                # video: cross-attention to text, MLP
                xv = xv + vb.cross_attn(xv.view(B, N, C), ctx, cbias).view(B, F_, S, C)
                xv = torch.addcmul(xv, g2, vb.mlp(modulated_norm(xv, sh2, sc2)))
                # action: cross-attention to text, MLP
                xa = xa + ab.cross_attn(xa, ctx, cbias)
                xa = torch.addcmul(xa, ag2, ab.mlp(modulated_norm(xa, ash2, asc2)))

            # final layers: shift/scale = table + timestep embedding (T2IFinalLayer)
            vm = self._rows(vid.final_layer.scale_shift_table + temb[:, None], B, F_)[:, :, None]
            v_out = vid.final_layer.linear(modulated_norm(xv, vm[..., 0, :], 1 + vm[..., 1, :]))
            am = self._rows(act.final_layer.scale_shift_table + atemb[:, None], B, T)
            ha = modulated_norm(xa, am[..., 0, :], 1 + am[..., 1, :])          # (B, T, Ca)
            a_out = self.head.unet(ha.transpose(1, 2), atemb[:B]).transpose(1, 2)
            return v_out, a_out

    def init_like_covar(model, seed):
        """CovarModel::init_parameters' rules (Open-Sora's choices), by parameter name."""
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for n, p in model.named_parameters():
                if n.endswith(".bias") or n.endswith("gate_video") or n.endswith("cross_attn.proj.weight") \
                        or n.endswith("final_layer.linear.weight"):
                    p.zero_()
                elif "norm" in n and n.endswith(".weight"):
                    p.fill_(1.0)
                elif n.endswith("scale_shift_table"):
                    p.normal_(0.0, 1.0 / math.sqrt(p.shape[-1]), generator=g)
                elif "embedding" in n or "pos_embed" in n or "t_embedder" in n or "t_block" in n:
                    p.normal_(0.0, 0.02, generator=g)
                else:
                    fan_out = p.shape[0]
                    fan_in = p.shape[1] if p.dim() > 1 else 1
                    for d in p.shape[2:]:
                        fan_in *= d
                        fan_out *= d
                    bound = math.sqrt(6.0 / (fan_in + fan_out))
                    p.uniform_(-bound, bound, generator=g)

    return CoVAR, init_like_covar


# ---- the measured work --------------------------------------------------------------------------

def make_inputs(torch, m, B):
    """bench_model.cpp's inputs: video uniform in [-1, 1], actions 0.1, text ids 2 (all valid)."""
    S = (m["height"] // m["patch"]) * (m["width"] // m["patch"])
    P = m["channels"] * m["patch"] ** 2
    g = torch.Generator().manual_seed(12345)
    video = torch.rand(B, m["frames"], S, P, generator=g) * 2 - 1
    actions = torch.full((B, m["action_steps"], m["action_dim"]), 0.1)
    ids = torch.full((B, m["text"]["tokens"]), 2, dtype=torch.long)
    mask = torch.ones(B, m["text"]["tokens"], dtype=torch.bool)
    return video, actions, ids, mask


def flow_loss(torch, model, flow, ratio, x0, a0, ids, mask, gen):
    """model/flow.cpp train_shard: x_t = t x1 + (1 - t) x0, frame 0 and a0 clean, target x1 - x0,
    per-modality MSE over the generated frames / action rows, text dropout for CFG."""
    import torch.nn.functional as F
    B = x0.shape[0]
    if flow["timestep_sampling"] == "uniform":
        t = torch.rand(B, generator=gen)
    else:
        t = torch.sigmoid(flow["logit_mean"] + flow["logit_std"] * torch.randn(B, generator=gen))
    t = ratio * t / (1 + (ratio - 1) * t)
    x1 = torch.randn(x0.shape, generator=gen)
    a1 = torch.randn(a0.shape, generator=gen)
    xt = torch.lerp(x0, x1, t.view(B, 1, 1, 1))
    xt[:, 0] = x0[:, 0]
    at = torch.lerp(a0, a1, t.view(B, 1, 1))
    at[:, 0] = a0[:, 0]
    drop = torch.rand(B, generator=gen) < flow["text_dropout"]
    vpred, apred = model(xt, at, t, ids, mask, drop)
    lv = F.mse_loss(vpred[:, 1:], (x1 - x0)[:, 1:])
    la = F.mse_loss(apred[:, 1:], (a1 - a0)[:, 1:])
    return flow["video_weight"] * lv + flow["action_weight"] * la


def euler_sample(torch, model, flow, ratio, steps, cfg_video, cfg_action, v0, a0, ids, mask, gen):
    """model/flow.cpp flow_sample: Euler from t = 1 to 0 with the shifted schedule; CFG only when a
    scale differs from 1 (then one extra pass on the null text per step)."""
    B, S, P = v0.shape
    F_, T, L = model.m["frames"], model.m["action_steps"], model.m["action_dim"]
    x = torch.randn(B, F_, S, P, generator=gen)
    x[:, 0] = v0
    a = torch.randn(B, T, L, generator=gen)
    a[:, 0] = a0
    cond = torch.zeros(B, dtype=torch.bool)
    uncond = torch.ones(B, dtype=torch.bool)
    need_uncond = cfg_video != 1.0 or cfg_action != 1.0
    for k in range(steps):
        t0 = shift_timestep(1.0 - k / steps, ratio)
        t1 = shift_timestep(1.0 - (k + 1) / steps, ratio)
        t = torch.full((B,), t0)
        vc, ac = model(x, a, t, ids, mask, cond)
        if need_uncond:
            vu, au = model(x, a, t, ids, mask, uncond)
            vc = torch.lerp(vu, vc, cfg_video)
            ac = torch.lerp(au, ac, cfg_action)
        dt = t1 - t0
        x[:, 1:].add_(vc[:, 1:], alpha=dt)
        a[:, 1:].add_(ac[:, 1:], alpha=dt)
    return x, a


def count_product_flops(torch, fn):
    """FLOPs of the matrix products (mm, addmm, bmm, baddbmm, convolutions and their backward)
    that fn() dispatches, forward and backward."""
    from torch.utils._python_dispatch import TorchDispatchMode
    aten = torch.ops.aten
    total = {"flops": 0.0}

    def conv_flops(x_shape, w_shape, out_shape, transposed, groups):
        if transposed:  # weight (Cin, Cout/groups, K): every input element meets Cout/g * K taps
            return 2.0 * math.prod(x_shape) * math.prod(w_shape[1:])
        return 2.0 * math.prod(out_shape) * math.prod(w_shape[1:])

    class Counter(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            p = func.overloadpacket
            if p is aten.mm:
                (mm_, kk), nn_ = args[0].shape, args[1].shape[1]
                total["flops"] += 2.0 * mm_ * kk * nn_
            elif p is aten.addmm:
                (mm_, kk), nn_ = args[1].shape, args[2].shape[1]
                total["flops"] += 2.0 * mm_ * kk * nn_
            elif p is aten.bmm:
                b, mm_, kk = args[0].shape
                total["flops"] += 2.0 * b * mm_ * kk * args[1].shape[2]
            elif p is aten.baddbmm:
                b, mm_, kk = args[1].shape
                total["flops"] += 2.0 * b * mm_ * kk * args[2].shape[2]
            elif p is aten.convolution:
                total["flops"] += conv_flops(args[0].shape, args[1].shape, out.shape, args[6], args[8])
            elif p is aten.convolution_backward:
                grad_out, x, w = args[0], args[1], args[2]
                transposed, groups, mask = args[7], args[9], args[10]
                f = conv_flops(x.shape, w.shape, grad_out.shape, transposed, groups)
                total["flops"] += f * (int(mask[0]) + int(mask[1]))
            elif p in (aten.matmul, aten.linear, aten.conv1d, aten.einsum):
                raise RuntimeError(f"undecomposed {p} reached the FLOP counter")
            return out

    with Counter():
        fn()
    return total["flops"]


def stats_ms(xs):
    return {"min": min(xs) * 1e3, "median": statistics.median(xs) * 1e3, "max": max(xs) * 1e3}


def strip_options(argv, names):
    """argv without the given options (and their values)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        name = a.split("=")[0]
        if name in names:
            skip = "=" not in a
            continue
        out.append(a)
    return out


def run_child(argv, extra):
    import tempfile
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    try:
        cmd = [sys.executable, os.path.abspath(__file__)] + argv + extra + ["--json", path]
        env = dict(os.environ)
        env.pop(REEXEC_MARK, None)
        r = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if r.returncode != 0:
            sys.exit(f"torch_baseline: {' '.join(extra)} failed:\n{r.stdout[-2000:]}")
        with open(path) as f:
            return json.load(f), r.stdout
    finally:
        os.unlink(path)


def search_best(args, argv):
    """--settings best: every OpenBLAS build x wait policy x core type, probed briefly; then the
    fastest measured in full (training and sampling may each have their own winner)."""
    base = strip_options(argv, {"--settings", "--wait-policy", "--coretype", "--blas-dir", "--json",
                                "--steps", "--warmup", "--sample-runs"})
    builds = installed_openblas() or [None]
    coretypes = ["env", "native"] if os.environ.get("OPENBLAS_CORETYPE") else ["native"]
    cands = []
    for b in builds:
        for w in ("active", "passive", "unset"):
            for c in coretypes:
                cands.append({"blas_dir": b, "wait_policy": w, "coretype": c})

    def flags(c):
        f = ["--settings", "fixed", "--wait-policy", c["wait_policy"], "--coretype", c["coretype"]]
        return f + (["--blas-dir", c["blas_dir"]] if c["blas_dir"] else [])

    def label(c):
        b = os.path.basename(c["blas_dir"]) if c["blas_dir"] else "system BLAS"
        core = os.environ.get("OPENBLAS_CORETYPE") if c["coretype"] == "env" else "native"
        return f"{b}, OMP_WAIT_POLICY={c['wait_policy']}, OPENBLAS_CORETYPE={core}"

    print(f"probing {len(cands)} settings ({args.threads} thread(s), {args.probe_steps} training steps and 2 "
          f"sampling runs each):")
    probes = []
    for c in cands:
        extra = flags(c) + ["--steps", str(args.probe_steps), "--warmup", "2", "--sample-runs", "2"]
        res, _ = run_child(base, extra)
        probes.append((c, res))
        tr = res.get("train_ms", {}).get("median")
        sm = res.get("sample30_ms", {}).get("median")
        print(f"  {label(c):<70} train {tr if tr is None else f'{tr:8.1f}'} ms  "
              f"sample {sm if sm is None else f'{sm:8.1f}'} ms", flush=True)
    result = {}
    best_train = best_sample = None
    if not args.skip_train:
        best_train = min(probes, key=lambda p: p[1]["train_ms"]["median"])[0]
    if not args.skip_sample:
        best_sample = min(probes, key=lambda p: p[1]["sample30_ms"]["median"])[0]
    full = ["--steps", str(args.steps), "--warmup", str(args.warmup), "--sample-runs", str(args.sample_runs)]
    if best_train is not None:
        same = best_sample == best_train
        res, out = run_child(base + ([] if same else ["--skip-sample"]), flags(best_train) + full)
        print(out)
        result = res
        result["settings"] = dict(best_train, label=label(best_train))
    if best_sample is not None and best_sample != best_train:
        res, out = run_child(base + ["--skip-train"], flags(best_sample) + full)
        print(out)
        for k in ("sample30_ms", "sample_steps", "cfg"):
            result[k] = res[k]
        if not result.get("settings"):
            result.update({k: v for k, v in res.items() if k not in result})
    if best_sample is not None:
        result["sample_settings"] = dict(best_sample, label=label(best_sample))
    result["probes"] = [dict(c, label=label(c), train_ms=r.get("train_ms"), sample30_ms=r.get("sample30_ms"))
                        for c, r in probes]
    print("best for training: " + (label(best_train) if best_train else "-"))
    print("best for sampling: " + (label(best_sample) if best_sample else "-"))
    if "train_ms" in result:
        print(f"training step median {result['train_ms']['median']:.1f} ms, {result['samples_per_s']:.2f} samples/s")
    if "sample30_ms" in result:
        print(f"sampling median {result['sample30_ms']['median']:.1f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
            f.write("\n")
        print(f"wrote {args.json}")


def main():
    argv = sys.argv[1:]
    args = parse_args(argv)
    if args.settings == "best" and os.environ.get(REEXEC_MARK) != "1" and not (args.check_names or args.count_flops):
        search_best(args, argv)
        return
    maybe_reexec(args, argv)

    import torch  # noqa: E402  (after the environment is in place)

    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    flush_denormal = torch.set_flush_denormal(True)
    CoVAR, init_like_covar = build_torch_model_code()

    m, flow, sample_cfg = load_config(args.config)
    model = CoVAR(m)
    init_like_covar(model, args.seed)
    n_params = sum(p.numel() for p in model.parameters())
    by_comp = {}
    for n, p in model.named_parameters():
        by_comp[component_of(n)] = by_comp.get(component_of(n), 0) + p.numel()

    if args.check_names:
        import struct
        with open(args.check_names, "rb") as f:
            (hlen,) = struct.unpack("<Q", f.read(8))
            header = json.loads(f.read(hlen))
        header.pop("__metadata__", None)
        ours = {n: list(p.shape) for n, p in model.named_parameters()}
        theirs = {n: v["shape"] for n, v in header.items()}
        missing = sorted(set(theirs) - set(ours))
        extra = sorted(set(ours) - set(theirs))
        shape = sorted(n for n in set(ours) & set(theirs) if ours[n] != theirs[n])
        for what, names in (("in the checkpoint, not in the torch model", missing),
                            ("in the torch model, not in the checkpoint", extra),
                            ("with different shapes", shape)):
            for n in names:
                print(f"  {what}: {n} {theirs.get(n)} {ours.get(n)}")
        print(f"{len(theirs)} checkpoint tensors, {len(ours)} torch parameters: "
              f"{len(missing)} missing, {len(extra)} extra, {len(shape)} shape mismatches")
        sys.exit(0 if not (missing or extra or shape) else 1)

    # covar's own figures, when its binary is there
    plan = run_covar_plan(args.covar, args.config)
    flops_port, fwd_flops_port = covar_flops_per_sample(m)
    print(f"config: {os.path.relpath(args.config)}  torch {torch.__version__}  threads {args.threads}")
    ok = True
    if plan is not None:
        cp = plan["params"]
        covar_total = sum(v for k, v in cp.items() if k not in ("total", "refine"))
        if cp.get("total") is not None and covar_total != cp["total"] - cp.get("refine", 0):
            sys.exit("torch_baseline: could not read covar plan's parameter table")
        print(f"parameters: torch {n_params:,}  covar plan {covar_total:,} "
              f"(total {cp.get('total', 0):,} less the refinement model's {cp.get('refine', 0):,})")
        for comp in sorted(set(by_comp) | (set(cp) - {"total", "refine"})):
            mark = "" if by_comp.get(comp, 0) == cp.get(comp, 0) else "   <-- differs"
            print(f"  {comp:<10} torch {by_comp.get(comp, 0):>10,}  covar {cp.get(comp, 0):>10,}{mark}")
            ok &= not mark
        if n_params != covar_total or not ok:
            sys.exit("torch_baseline: the torch model's parameter count differs from covar's")
        cf = plan["train_flops_per_sample"]
        if cf is not None:
            rel = abs(flops_port - cf) / cf
            print(f"train FLOPs/sample: {flops_port / 1e9:.4f} G by plan.cpp's count, "
                  f"covar plan prints {cf / 1e9:.3g} G ({rel:.2%} apart, print rounding)")
            if rel >= 5e-3:
                sys.exit("torch_baseline: the port of plan.cpp's FLOP count disagrees with covar plan")
    else:
        print(f"parameters: torch {n_params:,} ({args.covar} not found: not compared with covar plan)")
        for comp, v in sorted(by_comp.items()):
            print(f"  {comp:<10} {v:>10,}")
        print(f"train FLOPs/sample: {flops_port / 1e9:.4f} G by plan.cpp's count")
    flops_per_sample = args.train_flops_per_sample or flops_port

    ratio = shift_ratio(flow, m)
    gen = torch.Generator().manual_seed(args.seed)

    if args.count_flops:
        x0, a0, ids, mask = make_inputs(torch, m, args.batch)

        def fwd_bwd():
            flow_loss(torch, model, flow, ratio, x0, a0, ids, mask, gen).backward()

        got = count_product_flops(torch, fwd_bwd) / args.batch
        print(f"products performed by the torch model, forward + backward: {got / 1e9:.6f} GFLOP per "
              f"sample; covar's count {flops_port / 1e9:.6f} GFLOP ({got / flops_port - 1:+.3%})")
        sys.exit(0 if abs(got / flops_port - 1) < 1e-9 else 1)

    blas = sorted({ln.split()[-1] for ln in open("/proc/self/maps") if "blas" in ln.split()[-1]})
    blas_name = next((os.path.basename(b) for b in blas if "openblas" in b),
                     ", ".join(os.path.basename(b) for b in blas) or "unknown")
    print(f"BLAS: {', '.join(blas) or 'unknown'}")
    lapack = sorted({ln.split()[-1] for ln in open("/proc/self/maps") if "liblapack" in ln.split()[-1]})
    dirs = {os.path.dirname(x) for x in blas + lapack if "openblas" in x or "liblapack" in x}
    if len(dirs) > 1:
        print(f"WARNING: BLAS and LAPACK come from different builds ({', '.join(sorted(dirs))}): "
              "PERF-NOTES saw this slow the step 3x", file=sys.stderr)
    if not any("openblas" in b for b in blas):
        print("WARNING: PyTorch is not using OpenBLAS (the reference BLAS runs ~3 GFLOP/s here): "
              "install libopenblas0-openmp or pass --blas-dir; these figures are not a fair baseline",
              file=sys.stderr)
    print(f"env: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')} OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')} "
          f"GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES')} OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE')} "
          f"flush_denormal={flush_denormal} load average {os.getloadavg()[0]:.2f}")

    result = {"threads": args.threads, "batch": args.batch, "params": n_params, "blas_dirs": sorted(dirs),
              "autocast": args.autocast,
              "torch_version": torch.__version__, "blas": blas_name,
              "train_flops_per_sample": flops_per_sample, "forward_flops_per_sample": fwd_flops_port,
              "loadavg_start": os.getloadavg()[0],
              "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "OPENBLAS_NUM_THREADS",
                                                     "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "GLIBC_TUNABLES",
                                                     "LD_LIBRARY_PATH")}}

    if not args.skip_train:
        B = args.batch
        x0, a0, ids, mask = make_inputs(torch, m, B)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.999), eps=1e-8,
                                weight_decay=0.01)
        steps, fwd_bwd, phases = [], [], {"forward": [], "backward": [], "optimizer": []}
        for i in range(args.warmup + args.steps):
            if i == args.warmup:
                ru0 = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.autocast == "bf16"):
                loss = flow_loss(torch, model, flow, ratio, x0, a0, ids, mask, gen)
            loss = loss.float()
            t1 = time.perf_counter()
            loss.backward()
            t2 = time.perf_counter()
            opt.step()
            t3 = time.perf_counter()
            if not math.isfinite(loss.item()):
                sys.exit(f"torch_baseline: non-finite loss at step {i}")
            if i >= args.warmup:
                steps.append(t3 - t0)
                fwd_bwd.append(t2 - t0)
                phases["forward"].append(t1 - t0)
                phases["backward"].append(t2 - t1)
                phases["optimizer"].append(t3 - t2)
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        med = statistics.median(steps)
        result["train_ms"] = stats_ms(steps)
        result["train_phase_ms"] = {k: stats_ms(v) for k, v in phases.items()}
        result["train_fwd_bwd_ms"] = stats_ms(fwd_bwd)
        result["train_page_faults_per_step"] = (ru1.ru_minflt - ru0.ru_minflt) / args.steps
        result["train_sys_share"] = (ru1.ru_stime - ru0.ru_stime) / max(1e-9, (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime))
        result["samples_per_s"] = B / med
        result["gflops"] = flops_per_sample * B / med / 1e9
        result["train_loss_last"] = loss.item()
        del opt

    if not args.skip_sample:
        cfg_v = sample_cfg["cfg_video"] if args.cfg_video is None else args.cfg_video
        cfg_a = sample_cfg["cfg_action"] if args.cfg_action is None else args.cfg_action
        x0, a0, ids, mask = make_inputs(torch, m, 1)
        runs = []
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.autocast == "bf16"):
            for i in range(1 + args.sample_runs):
                t0 = time.perf_counter()
                euler_sample(torch, model, flow, ratio, args.sample_steps, cfg_v, cfg_a, x0[:, 0], a0[:, 0],
                             ids, mask, gen)
                if i >= 1:
                    runs.append(time.perf_counter() - t0)
        result["sample30_ms"] = stats_ms(runs)
        result["sample_steps"] = args.sample_steps
        result["cfg"] = [cfg_v, cfg_a]
    result["loadavg_end"] = os.getloadavg()[0]
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux

    # ---- report ----
    print()
    print(f"| what (PyTorch {torch.__version__}, {args.threads} thread{'s' if args.threads > 1 else ''}) "
          f"| min ms | median ms | max ms |")
    print("|---|---|---|---|")
    if "train_ms" in result:
        r = result["train_ms"]
        print(f"| training step, B={args.batch}: zero_grad + forward + backward + AdamW ({args.steps} steps) "
              f"| {r['min']:.1f} | {r['median']:.1f} | {r['max']:.1f} |")
        for k, v in result["train_phase_ms"].items():
            label = {"forward": "forward (with zero_grad, the noise draws and the loss)",
                     "backward": "backward", "optimizer": "AdamW step"}[k]
            print(f"|   {label} | {v['min']:.1f} | {v['median']:.1f} | {v['max']:.1f} |")
    if "sample30_ms" in result:
        r = result["sample30_ms"]
        print(f"| {args.sample_steps}-step Euler sampling, B=1, CFG {result['cfg'][0]:g}/{result['cfg'][1]:g} "
              f"({args.sample_runs} runs) | {r['min']:.1f} | {r['median']:.1f} | {r['max']:.1f} |")
    if "train_ms" in result:
        fb = result["train_fwd_bwd_ms"]["median"]
        print(f"\ntraining: {result['samples_per_s']:.2f} samples/s, {result['gflops']:.1f} GFLOP/s "
              f"({flops_per_sample / 1e9:.3f} GFLOP per sample, covar's count); forward+backward alone "
              f"(what bench_model's BM_TrainStep times) {fb:.1f} ms = {flops_per_sample * args.batch / fb / 1e6:.1f} GFLOP/s;"
              f" {result['train_page_faults_per_step']:.0f} page faults per step, system time "
              f"{result['train_sys_share']:.0%} of the CPU time")
    print(f"peak resident memory {result['peak_rss_mib']:.1f} MiB")
    print(f"load average {result['loadavg_start']:.2f} -> {result['loadavg_end']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
            f.write("\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
