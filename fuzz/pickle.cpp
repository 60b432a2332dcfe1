// The pickle subset (data/numpy_io.cpp: unpickle) on a raw stream, as CALVIN's
// lang_annotations/auto_lang_ann.npy holds one; a result is walked like the CALVIN reader does.
#include "data/numpy_io.h"
#include "fuzz.h"

namespace {
// Visits every object once (objects may be shared; unpickle refuses cycles). Iterative: the
// depth is bounded, but the walk must not be what overflows the stack.
size_t walk(const covar::data::PyRef& root) {
  std::vector<const covar::data::PyObj*> todo = {root.get()};
  size_t n = 0;
  while (!todo.empty() && n < 1'000'000) {
    const covar::data::PyObj* o = todo.back();
    todo.pop_back();
    ++n;
    if (!o) continue;
    for (const auto& i : o->items) todo.push_back(i.get());
    for (const auto& [k, v] : o->dict) todo.push_back(k.get()), todo.push_back(v.get());
    o->get("language");
    o->kind_name();
  }
  return n;
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  fuzz::expect_covar_error_or_success([&] { walk(data::unpickle(data::Bytes(data, data + size), "fuzz.pkl")); });
  return 0;
}
