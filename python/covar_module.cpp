// The `covar` Python module (docs/python.md): a policy bundle (or a run) as a Python object, and
// the embedded simulator for a rollout loop written in Python.
//
//   import covar
//   policy = covar.Policy("policies/tiny")
//   actions = policy.act(image_uint8_hwc, joint_state, "open the drawer", seed=0)   # (T, L)
//
// act() is sample_actions() (trainer/evaluate.h), the function `covar sample` calls, so the same
// bundle, frame, state, instruction and seed give the same bits. The GIL is released while it
// generates; calls on one Policy from several threads take turns (the models keep caches).
// covar's errors arrive as covar.Error with the message `covar` prints after "covar: ".
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <fmt/format.h>

#include <opencv2/core.hpp>

#include <mutex>
#include <string>
#include <vector>

#include "core/error.h"
#include "data/clip.h"
#include "data/rollout.h"
#include "data/spline.h"
#include "trainer/bundle.h"

namespace py = pybind11;

namespace covar {
namespace {

std::string shape_text(const py::array& a) {
  std::string s;
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s += (i ? ", " : "") + std::to_string(a.shape(i));
  return "(" + s + ")";
}

// An RGB image as a contiguous uint8 (h, w, 3) array; anything else is a covar.Error.
py::array_t<uint8_t, py::array::c_style> rgb_image(const py::array& image) {
  if (!image.dtype().is(py::dtype::of<uint8_t>()) || image.ndim() != 3 || image.shape(2) != 3)
    fail("image: expected a uint8 RGB array (height, width, 3), got {} {}", std::string(py::str(image.dtype())),
         shape_text(image));
  if (image.shape(0) < 1 || image.shape(1) < 1 || image.shape(0) > data::kMaxImageSide ||
      image.shape(1) > data::kMaxImageSide)
    fail("image: {} is not an image size", shape_text(image));
  return py::array_t<uint8_t, py::array::c_style>::ensure(image);
}

template <class T>
py::array_t<T> matrix(const std::vector<T>& v, size_t rows, size_t cols) {
  py::array_t<T> a({rows, cols});
  std::copy(v.begin(), v.end(), a.mutable_data());
  return a;
}

class PyPolicy {
 public:
  explicit PyPolicy(const std::string& path) : p_(Policy::open(path)) {}
  Policy& policy() { return *p_; }

  py::object act(const py::array& image, const std::vector<float>& joint_state, const std::string& instruction,
                 uint64_t seed, int control_stride, bool return_frames, bool refined) {
    const auto img = rgb_image(image);
    if (control_stride < 0)
      fail("control_stride: {} (0 = the model's rate, K >= 1 = K control frames per row)", control_stride);
    const ModelConfig& m = p_->config().model;
    const int T = m.action_steps, L = m.action_dim, H = m.height, W = m.width;
    SampledClip s;
    std::vector<double> controls;
    {
      py::gil_scoped_release release;
      std::lock_guard<std::mutex> lock(p_->mutex());
      std::vector<float> frame(size_t(3) * H * W);
      data::frame_to_tensor(img.data(), int(img.shape(0)), int(img.shape(1)), H, W, frame.data());
      const std::vector<float> a0 = p_->normalised_state(joint_state);
      s = sample_actions(p_->context(), p_->model(), refined ? p_->refine() : nullptr, frame, a0, instruction, seed);
      if (control_stride > 0) {
        data::ExecConfig exec;
        exec.action_stride = control_stride;
        exec.binary_gripper = p_->config().eval.binary_gripper;
        data::SmoothingSpline spline;
        const auto& plan = s.refined_raw.empty() ? s.raw_actions : s.refined_raw;
        controls = data::plan_to_controls(plan.data(), T, L, exec, spline);
      }
    }
    py::object actions = control_stride > 0
                             ? py::object(matrix(controls, controls.size() / size_t(L), size_t(L)))
                             : py::object(matrix(s.refined_raw.empty() ? s.raw_actions : s.refined_raw, T, L));
    if (!return_frames) return actions;
    const int F = m.frames;
    py::array_t<uint8_t> frames({size_t(F), size_t(H), size_t(W), size_t(3)});
    uint8_t* out = frames.mutable_data();
    for (int f = 0; f < F; ++f)  // (F, 3, H, W) in [-1, 1] -> (F, H, W, 3) uint8, as clip.png shows them
      for (int y = 0; y < H; ++y)
        for (int x = 0; x < W; ++x)
          for (int c = 0; c < 3; ++c)
            out[((size_t(f) * H + y) * W + x) * 3 + c] =
                cv::saturate_cast<uint8_t>((s.video[((size_t(f) * 3 + c) * H + y) * W + x] + 1.0f) * 127.5f);
    return py::make_tuple(actions, frames);
  }

 private:
  std::unique_ptr<Policy> p_;
};

// The policy's simulator: evaluation scene k, rendered at the resolution the policy was trained
// on, stepped one control frame at a time (data/sim.h).
class PySim {
 public:
  explicit PySim(PyPolicy& p) : policy_(&p.policy()) {
    if (!policy_->sim()) policy_->scene(0);  // fails: no simulator
    setup_ = *policy_->sim();
    sim_ = std::make_unique<data::Sim>(setup_.sim);
  }

  py::dict reset(int scene) {
    const data::EvalEpisode ep = policy_->scene(scene);
    state_ = ep.init;
    task_ = ep.task;
    py::dict d;
    d["task"] = ep.task->name;
    d["group"] = data::group_name(ep.task->group);
    d["instruction"] = ep.instruction;
    d["phrasing"] = scene < policy_->scene_count() / 2 ? kPhrasingTrain : kPhrasingHeldOut;
    return d;
  }
  py::array_t<uint8_t> render() const {
    need_reset();
    cv::Mat img;
    sim_->render(state_, setup_.render_height, setup_.render_width, img);
    py::array_t<uint8_t> a({size_t(img.rows), size_t(img.cols), size_t(3)});
    std::copy(img.data, img.data + img.total() * 3, a.mutable_data());
    return a;
  }
  // The arm's state as an action row (joints + gripper, or x, y, gripper), float32 as the
  // policy's a0 is.
  py::array_t<float> joint_state() const {
    need_reset();
    const std::vector<double> q = sim_->action_of(state_);
    py::array_t<float> a(py::ssize_t(q.size()));
    std::copy(q.begin(), q.end(), a.mutable_data());  // double -> float, as covar sample does
    return a;
  }
  void step(const std::vector<double>& command) {
    need_reset();
    if (int(command.size()) != sim_->action_dim())
      fail("step: a command of {} values, the simulator takes {}", command.size(), sim_->action_dim());
    sim_->step(state_, command);
  }
  bool success() const {
    need_reset();
    return data::Sim::success(*task_, state_);
  }
  std::vector<double> state() const {
    need_reset();
    return state_.to_vector();
  }

 private:
  void need_reset() const {
    if (!task_) fail("the simulator has no scene yet: call reset(scene) first");
  }
  Policy* policy_;
  SimSetup setup_;
  std::unique_ptr<data::Sim> sim_;
  data::SimState state_;
  const data::TaskSpec* task_ = nullptr;
};

}  // namespace
}  // namespace covar

PYBIND11_MODULE(covar, m) {
  using namespace covar;
  m.doc() = "covar policies and the embedded simulator (docs/python.md)";
  py::register_exception<covar::Error>(m, "Error", PyExc_RuntimeError);

  py::class_<PyPolicy>(m, "Policy")
      .def(py::init<const std::string&>(), py::arg("path"),
           "Opens a policy bundle (covar export), a run directory or a checkpoint directory.")
      .def("act", &PyPolicy::act, py::arg("image"), py::arg("joint_state"), py::arg("instruction"), py::arg("seed") = 0,
           py::arg("control_stride") = 0, py::arg("return_frames") = false, py::arg("refined") = true,
           "Actions (T, L) float32, raw, row 0 = the plan's a0, at the model's rate (rows "
           "action_stride "
           "control frames apart); control_stride=K: ((T-1)K+1, L) float64 brought to K control "
           "frames per "
           "row by covar's smoothing spline (K = action_stride: the simulator's control rate). The "
           "refined "
           "actions when the policy has a refinement model and refined=True. return_frames=True: "
           "(actions, frames (F, H, W, 3) uint8).")
      .def_property_readonly("action_steps", [](PyPolicy& p) { return p.policy().config().model.action_steps; })
      .def_property_readonly("action_dim", [](PyPolicy& p) { return p.policy().config().model.action_dim; })
      .def_property_readonly("action_stride", [](PyPolicy& p) { return p.policy().config().clip.action_stride; })
      .def_property_readonly("frames", [](PyPolicy& p) { return p.policy().config().model.frames; })
      .def_property_readonly(
          "image_size",
          [](PyPolicy& p) { return py::make_tuple(p.policy().config().model.height, p.policy().config().model.width); })
      .def_property_readonly("has_refine", [](PyPolicy& p) { return p.policy().refine() != nullptr; })
      .def_property_readonly("is_bundle", [](PyPolicy& p) { return p.policy().is_bundle(); })
      .def_property_readonly("step", [](PyPolicy& p) { return p.policy().step(); })
      .def_property_readonly("stage", [](PyPolicy& p) { return p.policy().stage(); })
      .def_property_readonly("weights", [](PyPolicy& p) { return p.policy().weights().weights; })
      .def_property_readonly("weights_hash",
                             [](PyPolicy& p) { return fmt::format("{:016x}", p.policy().weights().hash); })
      .def_property_readonly("scene_count", [](PyPolicy& p) { return p.policy().scene_count(); })
      .def_property_readonly("hold_frames", [](PyPolicy& p) {
        const auto& c = p.policy().config();
        return c.eval.hold_frames >= 0 ? c.eval.hold_frames : c.clip.action_stride * 4;
      });

  py::class_<PySim>(m, "Sim")
      .def(py::init<PyPolicy&>(), py::arg("policy"), py::keep_alive<1, 2>(),
           "The policy's simulator (simulator-trained policies only).")
      .def("reset", &PySim::reset, py::arg("scene"),
           "Starts evaluation scene k (covar sample --scene k); returns its task, group, "
           "instruction, phrasing.")
      .def("render", &PySim::render, "The observation (h, w, 3) uint8 RGB at the training data's resolution.")
      .def("joint_state", &PySim::joint_state, "The arm's state as an action row (L,) float32: the policy's a0.")
      .def("step", &PySim::step, py::arg("command"), "Executes one control frame: a command (L,) as act() rows.")
      .def("success", &PySim::success, "Whether the scene's task is done.")
      .def("state", &PySim::state, "The whole simulator state as a list of floats.");
}
