# Usage: python3 scripts/longest_functions.py [ROOT] [N]
# The longest function bodies in covar's product folders (heuristic: a definition line at column
# 0 or 2 that opens a brace after a parameter list; its length runs to the matching brace).
import os, re, sys
root = sys.argv[1] if len(sys.argv) > 1 else "."
folders = ["apps", "checkpoints", "comm", "core", "data", "model", "optim", "report", "sweep", "trainer", "worker"]
skip = re.compile(r"^\s*(if|for|while|switch|namespace|struct|class|enum|union|do|else|try|catch|return|case)\b")
out = []
for f in folders:
    for dp, _, files in os.walk(os.path.join(root, f)):
        for fn in files:
            if not fn.endswith((".cpp", ".h")): continue
            p = os.path.join(dp, fn)
            lines = open(p, errors="replace").read().split("\n")
            i = 0
            while i < len(lines):
                l = lines[i]
                ind = len(l) - len(l.lstrip())
                if ind in (0, 2) and l.rstrip().endswith("{") and not skip.match(l) and "=" not in l.split("(")[0]:
                    # the signature may start on earlier lines: find the line with the name and "("
                    j = i
                    while j > 0 and "(" not in lines[j] and i - j < 6: j -= 1
                    head = " ".join(x.strip() for x in lines[j:i + 1])
                    if "(" in head and ")" in head and not skip.match(lines[j]):
                        depth = 0; k = i
                        for k in range(i, len(lines)):
                            s = re.sub(r'"(\\.|[^"\\])*"', '""', lines[k])
                            s = re.sub(r"'(\\.|[^'\\])'", "''", s)
                            s = s.split("//")[0]
                            depth += s.count("{") - s.count("}")
                            if depth <= 0: break
                        name = re.search(r"([A-Za-z_][\w:~<>]*)\s*\(", head)
                        out.append((k - j + 1, f"{os.path.relpath(p, root)}:{j + 1}", name.group(1) if name else head[:40]))
                        if ind == 0: i = k
                i += 1
for n, where, name in sorted(out, reverse=True)[:int(sys.argv[2]) if len(sys.argv) > 2 else 10]:
    print(f"{n:4d}  {name}  {where}")
