#!/usr/bin/env python3
"""The table of one `bench/sitting.sh` directory (docs/performance.md): per round and thread count,
covar fp32 and bf16 against PyTorch's best fp32 and autocast bf16; step min / median in ms, the
speed-up of the medians, sampling medians and peak RSS.
  /usr/bin/python3 bench/sitting_table.py [DIR]   (default /tmp/covar-sitting)"""
import json
import os
import sys

d = sys.argv[1] if len(sys.argv) > 1 else "/tmp/covar-sitting"


def load(name):
    p = os.path.join(d, name)
    if not os.path.exists(p):
        return None
    with open(p) as f:
        return json.load(f)


def covar_ms(j, key):
    s = j[key]
    return s["min"] * 1e3, s["median"] * 1e3


def torch_ms(j, key):
    s = j[key]
    return s["min"], s["median"]


print("| round, threads | covar fp32 step | PyTorch best fp32 | speed-up | covar bf16 step | PyTorch autocast bf16 "
      "| speed-up | covar bf16 / fp32 | sample30 fp32: covar / PyTorch | speed-up | sample30 bf16: covar / PyTorch "
      "| speed-up | peak RSS fp32, bf16 (covar / PyTorch) | share of library SGEMM (fp32, 1 thread) |")
print("|" + "---|" * 14)
rounds = sorted({int(n.split("-r")[1].split("-")[0]) for n in os.listdir(d) if n.endswith(".json") and "-r" in n})
for r in rounds:
    for t in (1, 2):
        cf, tf = load(f"covar-fp32-r{r}-t{t}.json"), load(f"torch-fp32-r{r}-t{t}.json")
        cb, tb = load(f"covar-bf16-r{r}-t{t}.json"), load(f"torch-bf16-r{r}-t{t}.json")
        if not (cf and tf and cb and tb):
            continue
        f_min, f_med = covar_ms(cf, "train_step_s")
        b_min, b_med = covar_ms(cb, "train_step_s")
        pf_min, pf_med = torch_ms(tf, "train_ms")
        pb_min, pb_med = torch_ms(tb, "train_ms")
        sf, sb = cf["sample_s"]["median"] * 1e3, cb["sample_s"]["median"] * 1e3
        psf, psb = tf["sample30_ms"]["median"], tb["sample30_ms"]["median"]
        share = cf["shares"]["library_sgemm"]
        print(f"| {r}, {t} thread{'s' if t > 1 else ''} | {f_min:.0f} / {f_med:.0f} | {pf_min:.0f} / {pf_med:.0f} "
              f"| {pf_med / f_med:.2f}× | {b_min:.0f} / {b_med:.0f} | {pb_min:.0f} / {pb_med:.0f} | {pb_med / b_med:.2f}× "
              f"| {f_med / b_med:.2f}× | {sf:.0f} / {psf:.0f} | {psf / sf:.2f}× | {sb:.0f} / {psb:.0f} | {psb / sb:.2f}× "
              f"| {cf['peak_rss_mib'] / tf['peak_rss_mib']:.2f}, {cb['peak_rss_mib'] / tb['peak_rss_mib']:.2f} "
              f"| {share:.2f} |")
for r in rounds:
    for t in (1, 2):
        for kind in ("fp32", "bf16"):
            j = load(f"torch-{kind}-r{r}-t{t}.json")
            if j:
                s = j.get("settings", {}).get("label", "?")
                ss = j.get("sample_settings", {}).get("label", s)
                print(f"PyTorch {kind} round {r}, {t} thread(s): training {s}; sampling {ss}")
