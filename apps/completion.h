// `covar completion bash`: a bash completion script generated from the CLI11 definition itself
// (subcommands, each one's options, the kind of value each takes), so it never falls behind.
#pragma once

#include <CLI/CLI.hpp>

#include <string>

namespace covar::cli {

// The script for the program `prog`: defines _<prog> and registers it with `complete -F`.
std::string bash_completion(const CLI::App& app, const std::string& prog);

}  // namespace covar::cli
