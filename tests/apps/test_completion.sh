#!/bin/bash
# The bash completion script of `covar completion bash` (issue 19 item 7), sourced in /bin/bash
# the way bash-completion does (inside a function), then asked what it completes:
# subcommands, flags per subcommand (nested ones too), config files for config arguments, paths
# for file arguments, choices, nothing for numbers. And the script the build installs is the
# binary's own output.   test_completion.sh COVAR_BINARY GENERATED_FILE
set -u
covar=$1 generated=$2
failures=0
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

"$covar" completion bash >"$tmp/covar.bash" || { echo "FAIL: covar completion bash exited $?"; exit 1; }
cmp -s "$tmp/covar.bash" "$generated" || { echo "FAIL: $generated differs from covar completion bash"; failures=1; }
load() { source "$tmp/covar.bash"; }  # declare -g keeps the tables when sourced in a function
load
[[ $(complete -p covar) == "complete -F _covar covar" ]] || { echo "FAIL: not registered: $(complete -p covar)"; failures=1; }

# expect "WORDS ..." "COMPLETIONS ...": COMP_WORDS from the words, the cursor on the last one.
expect() {
  local words=$1 want=$2 got
  read -ra COMP_WORDS <<<"$words"
  [[ $words == *' ' ]] && COMP_WORDS+=("")
  COMP_CWORD=$((${#COMP_WORDS[@]} - 1))
  COMPREPLY=()
  _covar
  got=$(printf '%s\n' "${COMPREPLY[@]}" | sort | paste -sd' ')
  if [[ $got == "$want" ]]; then
    echo "ok    '$words' -> $got"
  else
    echo "FAIL  '$words' -> '$got', expected '$want'"
    failures=1
  fi
}

expect "covar tr" "train"
expect "covar train --wo" "--workers"
expect "covar s" "sample sweep"
expect "covar --v" "--version"
expect "covar data g" "generate"
expect "covar data generate --o" "--out"
expect "covar data generate --action-space " "ee joint"
expect "covar completion " "bash"
expect "covar train --workers " ""                      # a number: nothing to offer
expect "covar train cfg.toml --workers 2 --no" "--no-eval"
expect "covar config show --d" "--defaults"

# Config arguments complete *.toml files and directories; other file arguments any path.
mkdir -p "$tmp/cfg/sub" && touch "$tmp/cfg/a.toml" "$tmp/cfg/b.toml" "$tmp/cfg/notes.txt"
expect "covar train $tmp/cfg/" "$tmp/cfg/a.toml $tmp/cfg/b.toml $tmp/cfg/sub"
expect "covar sweep $tmp/cfg/a" "$tmp/cfg/a.toml"
expect "covar config show $tmp/cfg/n" ""
expect "covar train --workers 2 $tmp/cfg/b" "$tmp/cfg/b.toml"   # the option's value is skipped
expect "covar train $tmp/cfg/a.toml $tmp/cfg/" ""                # then come key=value overrides
expect "covar report $tmp/cfg/n" "$tmp/cfg/notes.txt"
expect "covar train $tmp/cfg/a.toml --run-dir $tmp/cfg/s" "$tmp/cfg/sub"

exit $failures
