#include "data/sim.h"

#include <Eigen/Dense>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <numbers>

#include "core/config.h"
#include "core/error.h"
#include "core/rng.h"

namespace covar::data {

using namespace layout;

void read_config(const ConfigNode& n, SimConfig& c) {
  n.read_in_range("joints", c.joints, 3, 8);  // 2 links cannot reach the button
  n.read_in_range("reach", c.reach, 0.5, 1.2);
  n.read_in_range("substeps", c.substeps, 1, 64);
  n.read_in_range("max_frames", c.max_frames, 16, 4096);
  n.read_choice("action_space", c.action_space, {"joint", "ee"});
  n.read_choice("scenes", c.scenes, {"per_task", "shared"});
  n.check_unknown();
}

namespace {

double dist(Vec2 a, Vec2 b) {
  return std::hypot(a.x - b.x, a.y - b.y);
}
double clampd(double v, double lo, double hi) {
  return std::min(hi, std::max(lo, v));
}

Vec2 drawer_handle(double d) {
  return {(kDrawerX0 + kDrawerX1) / 2, kDrawerFront - d - 0.015};
}
Vec2 door_handle(double s) {
  return {kCabinetX0 + kDoorWidth / 2 + s, kDoorY - 0.015};
}

double sign_of(double v) {
  return v < 0 ? -1.0 : 1.0;
}

// Moves square b (half size kBlockHalf) out of the disc (c, r).
void push_square_by_disc(Vec2 c, double r, Vec2& b) {
  const double h = kBlockHalf;
  const double dx = c.x - b.x, dy = c.y - b.y;
  if (std::abs(dx) <= h && std::abs(dy) <= h) {  // centre inside: least penetration axis
    const double px = h + r - std::abs(dx), py = h + r - std::abs(dy);
    if (px < py)
      b.x -= sign_of(dx) * px;
    else
      b.y -= sign_of(dy) * py;
    return;
  }
  const double ex = dx - clampd(dx, -h, h), ey = dy - clampd(dy, -h, h);
  const double d = std::hypot(ex, ey);
  if (d < r) {
    b.x -= ex / d * (r - d);
    b.y -= ey / d * (r - d);
  }
}

// Separates two overlapping squares along the axis of least overlap, half each.
void separate_squares(Vec2& a, Vec2& b) {
  const double w = 2 * kBlockHalf;
  const double ox = w - std::abs(b.x - a.x), oy = w - std::abs(b.y - a.y);
  if (ox <= 0 || oy <= 0) return;
  if (ox < oy) {
    const double s = sign_of(b.x - a.x) * ox / 2;
    a.x -= s;
    b.x += s;
  } else {
    const double s = sign_of(b.y - a.y) * oy / 2;
    a.y -= s;
    b.y += s;
  }
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// State

std::vector<double> SimState::to_vector() const {
  std::vector<double> v(q);
  v.push_back(gripper);
  v.push_back(static_cast<double>(static_cast<int>(held)));
  for (const Vec2& b : blocks) {
    v.push_back(b.x);
    v.push_back(b.y);
  }
  v.push_back(drawer);
  v.push_back(door);
  v.push_back(light ? 1.0 : 0.0);
  return v;
}

SimState SimState::from_vector(const std::vector<double>& v, int joints) {
  COVAR_ASSERT(static_cast<int>(v.size()) == state_dim(joints), "state size {} for {} joints", v.size(), joints);
  SimState s;
  s.q.assign(v.begin(), v.begin() + joints);
  size_t i = joints;
  s.gripper = v[i++];
  s.held = static_cast<Held>(static_cast<int>(std::lround(v[i++])));
  for (Vec2& b : s.blocks) {
    b.x = v[i++];
    b.y = v[i++];
  }
  s.drawer = v[i++];
  s.door = v[i++];
  s.light = v[i++] > 0.5;
  return s;
}

// ---------------------------------------------------------------------------------------------
// Tasks

const char* group_name(TaskGroup g) {
  static constexpr const char* kNames[] = {"drawer", "cabinet", "light", "pick", "push"};  // TaskGroup's order
  return kNames[static_cast<int>(g)];
}

const std::vector<TaskSpec>& all_tasks() {
  static const std::vector<TaskSpec> tasks = [] {
    std::vector<TaskSpec> t;
    t.push_back({"open_drawer",
                 TaskGroup::kDrawer,
                 -1,
                 +1,
                 {"open the drawer", "pull the drawer open", "slide the drawer out"},
                 {"pull open the drawer"}});
    t.push_back({"close_drawer",
                 TaskGroup::kDrawer,
                 -1,
                 -1,
                 {"close the drawer", "push the drawer shut", "slide the drawer in"},
                 {"push the drawer in"}});
    t.push_back({"slide_door_left",
                 TaskGroup::kCabinet,
                 -1,
                 -1,
                 {"slide the door to the left", "move the cabinet door left", "push the sliding door leftwards"},
                 {"slide the cabinet door left"}});
    t.push_back({"slide_door_right",
                 TaskGroup::kCabinet,
                 -1,
                 +1,
                 {"slide the door to the right", "move the cabinet door right", "push the sliding door rightwards"},
                 {"slide the cabinet door right"}});
    t.push_back({"turn_on_light",
                 TaskGroup::kLight,
                 -1,
                 +1,
                 {"turn on the light", "switch the light on", "press the button to turn on the light"},
                 {"switch on the light"}});
    t.push_back({"turn_off_light",
                 TaskGroup::kLight,
                 -1,
                 -1,
                 {"turn off the light", "switch the light off", "press the button to turn off the light"},
                 {"switch off the light"}});
    const char* colours[3] = {"red", "green", "blue"};
    for (int b = 0; b < 3; ++b) {
      const std::string c = colours[b];
      t.push_back({"pick_" + c + "_block",
                   TaskGroup::kPick,
                   b,
                   0,
                   {"pick up the " + c + " block and place it on the pad", "put the " + c + " block on the pad",
                    "move the " + c + " block onto the pad"},
                   {"place the " + c + " block on the pad"}});
    }
    for (int b = 0; b < 3; ++b) {
      const std::string c = colours[b];
      for (int dir : {-1, +1}) {
        const std::string side = dir < 0 ? "left" : "right";
        t.push_back({"push_" + c + "_block_" + side,
                     TaskGroup::kPush,
                     b,
                     dir,
                     {"push the " + c + " block to the " + side, "slide the " + c + " block " + side,
                      "shove the " + c + " block towards the " + side + " side"},
                     {"shove the " + c + " block to the " + side}});
      }
    }
    return t;
  }();
  return tasks;
}

const TaskSpec& find_task(const std::string& name) {
  std::vector<std::string> names;
  for (const TaskSpec& t : all_tasks()) {
    if (t.name == name) return t;
    names.push_back(t.name);
  }
  const std::string near = nearest(name, names);
  fail("unknown task '{}'{}", name, near.empty() ? "" : fmt::format(" (did you mean '{}'?)", near));
}

std::vector<std::string> expand_tasks(const std::vector<std::string>& items) {
  std::vector<bool> chosen(all_tasks().size(), false);
  for (const std::string& item : items) {
    bool matched = false;
    for (size_t i = 0; i < all_tasks().size(); ++i) {
      const TaskSpec& t = all_tasks()[i];
      if (t.name == item || group_name(t.group) == item) {
        chosen[i] = true;
        matched = true;
      }
    }
    if (!matched) {
      std::vector<std::string> names{"drawer", "cabinet", "light", "pick", "push"};
      for (const TaskSpec& t : all_tasks()) names.push_back(t.name);
      const std::string near = nearest(item, names);
      fail("unknown task or task group '{}'{}", item, near.empty() ? "" : fmt::format(" (did you mean '{}'?)", near));
    }
  }
  std::vector<std::string> out;
  for (size_t i = 0; i < chosen.size(); ++i)
    if (chosen[i]) out.push_back(all_tasks()[i].name);
  return out;
}

std::string group_of_task_name(const std::string& n) {
  for (const TaskSpec& t : all_tasks())
    if (t.name == n) return group_name(t.group);
  auto has = [&](const char* s) { return n.find(s) != std::string::npos; };
  if (has("drawer")) return "drawer";
  if (has("slider") || has("door") || has("cabinet")) return "cabinet";
  if (has("light") || has("lamp") || has("led")) return "light";
  if (has("push")) return "push";
  if (has("lift") || has("pick") || has("place") || has("stack")) return "pick";
  return "other";
}

// ---------------------------------------------------------------------------------------------
// Arm

Sim::Sim(SimConfig cfg) : cfg_(cfg) {
  if (cfg_.joints < 3 || cfg_.joints > 8) fail("sim.joints must be in [3, 8], got {}", cfg_.joints);
  const int n = cfg_.joints;
  // Link lengths proportional to n, n-1, ..., 1: a long upper arm, a short wrist.
  const double total = n * (n + 1) / 2.0;
  for (int j = 0; j < n; ++j) links_.push_back(cfg_.reach * (n - j) / total);
  lo_.assign(n, -2.6);
  hi_.assign(n, 2.6);
  lo_[0] = 0.05;
  hi_[0] = std::numbers::pi - 0.05;
}

std::vector<double> Sim::rest_pose() const {
  std::vector<double> q(cfg_.joints, -2.4 / (cfg_.joints - 1));
  q[0] = 1.9;
  return q;
}

std::vector<Vec2> Sim::fk_points(const std::vector<double>& q) const {
  std::vector<Vec2> p{{kBaseX, kBaseY}};
  double angle = 0;
  for (int j = 0; j < cfg_.joints; ++j) {
    angle += q[j];
    p.push_back({p.back().x + links_[j] * std::cos(angle), p.back().y + links_[j] * std::sin(angle)});
  }
  return p;
}

std::vector<double> Sim::ik(Vec2 target, const std::vector<double>& q_start) const {
  const int n = cfg_.joints;
  std::vector<double> q = q_start;
  const std::vector<double> rest = rest_pose();
  Eigen::MatrixXd jac(2, n);
  for (int it = 0; it < 40; ++it) {
    const std::vector<Vec2> p = fk_points(q);
    const Vec2 ee = p.back();
    const Eigen::Vector2d e(target.x - ee.x, target.y - ee.y);
    if (e.norm() < 1e-7) break;
    for (int j = 0; j < n; ++j) {
      jac(0, j) = -(ee.y - p[j].y);
      jac(1, j) = ee.x - p[j].x;
    }
    // A joint at a limit that the step would push further out is taken out of the Jacobian and
    // the step solved again, so the other joints take up the motion (otherwise the clamp eats
    // the step and the arm stalls short of a reachable target).
    Eigen::VectorXd dq;
    for (int pass = 0; pass < 2; ++pass) {
      const double damping = 0.02;
      const Eigen::Matrix2d jjt = jac * jac.transpose() + damping * damping * Eigen::Matrix2d::Identity();
      const Eigen::MatrixXd pinv = jac.transpose() * jjt.inverse();  // (n, 2)
      Eigen::VectorXd toward_rest(n);
      for (int j = 0; j < n; ++j) toward_rest(j) = jac.col(j).isZero() ? 0.0 : 0.05 * (rest[j] - q[j]);
      dq = pinv * e + (Eigen::MatrixXd::Identity(n, n) - pinv * jac) * toward_rest;
      bool blocked = false;
      for (int j = 0; j < n; ++j)
        if ((q[j] + dq(j) > hi_[j] || q[j] + dq(j) < lo_[j]) && !jac.col(j).isZero()) {
          jac.col(j).setZero();
          blocked = true;
        }
      if (!blocked) break;
    }
    for (int j = 0; j < n; ++j) q[j] = clampd(q[j] + dq(j), lo_[j], hi_[j]);
  }
  return q;
}

// ---------------------------------------------------------------------------------------------
// Scenes

SimState Sim::reset(const TaskSpec& task, uint64_t seed, uint64_t episode, uint32_t attempt) const {
  // stage = task index keeps tasks' scenes apart (scenes = "per_task"), or 0 for every task
  // (scenes = "shared"); step = attempt (the generator retries an episode whose expert failed
  // with attempt + 1).
  uint32_t task_index = 0;
  for (size_t i = 0; i < all_tasks().size(); ++i)
    if (all_tasks()[i].name == task.name) task_index = static_cast<uint32_t>(i);
  const bool shared = cfg_.scenes == "shared";
  const CounterRng rng(seed, RngStream::kSim, shared ? 0 : task_index, attempt, episode);
  uint64_t k = 0;
  auto u = [&](double lo, double hi) { return lo + (hi - lo) * rng.uniform(k++); };
  // A task's own precondition comes from draws past the shared ones (shared scenes), so that
  // it does not shift the blocks' draws of the tasks that keep them.
  uint64_t k_own = 1u << 20;
  auto own = [&](double lo, double hi) { return shared ? lo + (hi - lo) * rng.uniform(k_own++) : u(lo, hi); };

  SimState s;
  s.q = rest_pose();
  for (int j = 0; j < cfg_.joints; ++j) s.q[j] = clampd(s.q[j] + u(-0.15, 0.15), lo_[j], hi_[j]);
  s.gripper = 0;

  s.drawer = u(0, kDrawerMax);
  s.door = u(0, kDoorMax);
  s.light = u(0, 1) < 0.5;
  if (task.group == TaskGroup::kDrawer) s.drawer = task.direction > 0 ? own(0, 0.03) : own(0.12, kDrawerMax);
  if (task.group == TaskGroup::kCabinet) s.door = task.direction < 0 ? own(0.12, kDoorMax) : own(0, 0.04);
  if (task.group == TaskGroup::kLight) s.light = task.direction < 0;

  // Blocks: well apart, in the middle of the table; for a push, nothing in the target's path.
  for (int tries = 0;; ++tries) {
    for (Vec2& b : s.blocks) b = {u(0.34, 0.66), u(0.30, 0.56)};
    bool ok = true;
    for (int i = 0; i < 3 && ok; ++i)
      for (int j = i + 1; j < 3 && ok; ++j)
        if (dist(s.blocks[i], s.blocks[j]) < 0.11) ok = false;
    if (ok && task.group == TaskGroup::kPush) {
      const Vec2 t = s.blocks[task.block];
      for (int i = 0; i < 3 && ok; ++i) {
        if (i == task.block) continue;
        const Vec2 o = s.blocks[i];
        // Nothing in the path of block and fist, nor near where the fist closes.
        const bool in_path = (o.x - t.x) * task.direction > -0.2;
        if (in_path && std::abs(o.y - t.y) < 0.1) ok = false;
      }
    }
    if (ok) break;
    COVAR_ASSERT(tries < 100000, "scene sampling did not converge");
  }
  return s;
}

// ---------------------------------------------------------------------------------------------
// Physics

std::vector<double> Sim::action_of(const SimState& s) const {
  std::vector<double> a;
  if (ee_actions()) {
    const Vec2 e = fk(s.q);
    a = {e.x, e.y};
  } else {
    a = s.q;
  }
  a.push_back(s.gripper);
  return a;
}

void Sim::step(SimState& s, const std::vector<double>& action) const {
  COVAR_ASSERT(static_cast<int>(action.size()) == action_dim(), "action size {} != {}", action.size(), action_dim());
  const double g = action.back();
  if (ee_actions()) {
    const bool finite = std::isfinite(action[0]) && std::isfinite(action[1]);
    step_joints(s, finite ? ik({action[0], action[1]}, s.q) : s.q, g);
  } else {
    step_joints(s, std::vector<double>(action.begin(), action.end() - 1), g);
  }
}

void Sim::step_joints(SimState& s, const std::vector<double>& q_target, double gripper) const {
  COVAR_ASSERT(static_cast<int>(q_target.size()) == cfg_.joints, "joint targets {} != {}", q_target.size(),
               cfg_.joints);
  std::vector<double> target(cfg_.joints);
  for (int j = 0; j < cfg_.joints; ++j) target[j] = clampd(q_target[j], lo_[j], hi_[j]);
  const double g_target = clampd(std::isfinite(gripper) ? gripper : 0.0, 0.0, 1.0);
  const std::vector<double> q0 = s.q;
  const double g0 = s.gripper;
  const double move = dist(fk(q0), fk(target));
  const int n = std::clamp(static_cast<int>(std::ceil(move / 0.008)), cfg_.substeps, 64);
  std::vector<double> q(cfg_.joints);
  double g_prev = g0;
  for (int k = 1; k <= n; ++k) {
    const double a = static_cast<double>(k) / n;
    for (int j = 0; j < cfg_.joints; ++j) q[j] = q0[j] + a * (target[j] - q0[j]);
    const double g = g0 + a * (g_target - g0);
    substep(s, q, g_prev, g);
    g_prev = g;
  }
}

void Sim::substep(SimState& s, const std::vector<double>& q, double g_prev, double g) const {
  s.q = q;
  const Vec2 ee = fk(q);
  if (g_prev < 0.5 && g >= 0.5 && s.held == Held::kNone) {
    int best = -1;
    double best_d = kGraspRadius;
    for (int i = 0; i < 3; ++i) {
      const double d = dist(ee, s.blocks[i]);
      if (d < best_d) {
        best = i;
        best_d = d;
      }
    }
    if (best >= 0) {
      s.held = static_cast<Held>(best);
    } else if (dist(ee, drawer_handle(s.drawer)) < kGraspRadius) {
      s.held = Held::kDrawer;
    } else if (dist(ee, door_handle(s.door)) < kGraspRadius) {
      s.held = Held::kDoor;
    } else if (dist(ee, kButton) < kButtonRadius) {
      s.light = !s.light;
    }
  }
  if (g < 0.5) s.held = Held::kNone;
  s.gripper = g;

  const int held = static_cast<int>(s.held);
  if (held >= 0 && held < 3) {
    s.blocks[held] = {clampd(ee.x, kBlockHalf, 1 - kBlockHalf), clampd(ee.y, kBlockHalf, 1 - kBlockHalf)};
  } else if (s.held == Held::kDrawer) {
    s.drawer = clampd(kDrawerFront - 0.015 - ee.y, 0, kDrawerMax);
    if (dist(ee, drawer_handle(s.drawer)) > 0.06) s.held = Held::kNone;  // slipped off
  } else if (s.held == Held::kDoor) {
    s.door = clampd(ee.x - (kCabinetX0 + kDoorWidth / 2), 0, kDoorMax);
    if (dist(ee, door_handle(s.door)) > 0.06) s.held = Held::kNone;
  }

  if (g >= 0.5 && (held < 0 || held >= 3)) {
    // The closed fist (a disc) pushes blocks (axis-aligned squares); blocks push each other.
    // Square faces push along their normals, so a head-on push is stable (a disc-on-disc push
    // would drift sideways).
    for (int sweep = 0; sweep < 4; ++sweep) {
      for (Vec2& b : s.blocks) push_square_by_disc(ee, kFistRadius, b);
      for (int i = 0; i < 3; ++i)
        for (int j = i + 1; j < 3; ++j) separate_squares(s.blocks[i], s.blocks[j]);
      for (Vec2& b : s.blocks) b = {clampd(b.x, kBlockHalf, 1 - kBlockHalf), clampd(b.y, kBlockHalf, 1 - kBlockHalf)};
    }
  }
}

bool Sim::success(const TaskSpec& task, const SimState& s) {
  switch (task.group) {
    case TaskGroup::kDrawer:
      return task.direction > 0 ? s.drawer > 0.11 : s.drawer < 0.03;
    case TaskGroup::kCabinet:
      return task.direction < 0 ? s.door < 0.03 : s.door > 0.14;
    case TaskGroup::kLight:
      return s.light == (task.direction > 0);
    case TaskGroup::kPick: {
      const Vec2 b = s.blocks[task.block];
      return static_cast<int>(s.held) != task.block && std::abs(b.x - kPad.x) < kPadHalf &&
             std::abs(b.y - kPad.y) < kPadHalf;
    }
    case TaskGroup::kPush: {
      const Vec2 b = s.blocks[task.block];
      return static_cast<int>(s.held) != task.block && (task.direction < 0 ? b.x < 0.25 : b.x > 0.75);
    }
  }
  return false;
}

// ---------------------------------------------------------------------------------------------
// Rendering

void Sim::render(const SimState& s, int height, int width, cv::Mat& out) const {
  COVAR_ASSERT(height > 0 && width > 0, "image size");
  const int big = std::max(height, width);
  const int ss = big <= 96 ? 4 : big <= 256 ? 2 : 1;  // supersampling, then area downscale
  const int H = height * ss, W = width * ss;
  cv::Mat canvas(H, W, CV_8UC3, cv::Scalar(222, 205, 172));
  constexpr int kShift = 4;
  auto px = [&](Vec2 p) {
    return cv::Point(static_cast<int>(std::lround(p.x * W * (1 << kShift))),
                     static_cast<int>(std::lround((1.0 - p.y) * H * (1 << kShift))));
  };
  auto rect = [&](double x0, double y0, double x1, double y1, cv::Scalar c) {
    cv::rectangle(canvas, px({x0, y1}), px({x1, y0}), c, cv::FILLED, cv::LINE_8, kShift);
  };
  auto circle = [&](Vec2 p, double r, cv::Scalar c, int thick = cv::FILLED) {
    cv::circle(canvas, px(p), static_cast<int>(std::lround(r * W * (1 << kShift))), c,
               thick < 0 ? thick : std::max(1, thick * ss), cv::LINE_8, kShift);
  };
  const double scale = static_cast<double>(W);
  // Pad.
  rect(kPad.x - kPadHalf, kPad.y - kPadHalf, kPad.x + kPadHalf, kPad.y + kPadHalf, {245, 245, 240});
  // Drawer: housing at the far edge, the drawer box sliding towards the arm.
  rect(kDrawerX0 - 0.01, kDrawerFront, kDrawerX1 + 0.01, 0.99, {110, 70, 40});
  rect(kDrawerX0, kDrawerFront - s.drawer, kDrawerX1, kDrawerFront - s.drawer + 0.18, {165, 115, 70});
  rect(kDrawerX0 + 0.02, kDrawerFront - s.drawer + 0.02, kDrawerX1 - 0.02,
       std::min(kDrawerFront - 0.0, kDrawerFront - s.drawer + 0.16), {130, 90, 55});
  circle(drawer_handle(s.drawer), 0.018, {50, 35, 20});
  // Cabinet with its sliding door.
  rect(kCabinetX0, kDoorY, kCabinetX1, 0.97, {70, 70, 80});
  rect(kCabinetX0 + s.door, kDoorY, kCabinetX0 + s.door + kDoorWidth, 0.97, {175, 180, 190});
  circle(door_handle(s.door), 0.016, {40, 40, 50});
  // Button and light.
  circle(kButton, kButtonRadius, {150, 30, 30});
  circle(kButton, kButtonRadius * 0.6, {200, 50, 50});
  circle(kLight, 0.045, s.light ? cv::Scalar(255, 235, 60) : cv::Scalar(60, 60, 60));
  // Blocks.
  const cv::Scalar colours[3] = {{215, 40, 40}, {40, 165, 60}, {40, 75, 215}};
  for (int i = 0; i < 3; ++i) {
    const Vec2 b = s.blocks[i];
    const bool lifted = static_cast<int>(s.held) == i;
    const double h = lifted ? kBlockHalf * 1.15 : kBlockHalf;  // a lifted block looks larger
    rect(b.x - h, b.y - h, b.x + h, b.y + h, colours[i]);
  }
  // Arm.
  const std::vector<Vec2> p = fk_points(s.q);
  const int link_thick = std::max(1, static_cast<int>(std::lround(0.022 * scale)));
  for (size_t j = 0; j + 1 < p.size(); ++j)
    cv::line(canvas, px(p[j]), px(p[j + 1]), {85, 85, 95}, link_thick, cv::LINE_8, kShift);
  for (size_t j = 0; j + 1 < p.size(); ++j) circle(p[j], 0.016, {50, 50, 60});
  // Gripper: an open ring, or a closed orange fist.
  if (s.gripper >= 0.5) {
    circle(p.back(), kFistRadius, {240, 140, 30});
  } else {
    const double r = kFistRadius + (0.5 - s.gripper) * 0.02;
    cv::circle(canvas, px(p.back()), static_cast<int>(std::lround(r * scale * (1 << kShift))), {240, 140, 30},
               std::max(1, static_cast<int>(0.008 * scale)), cv::LINE_8, kShift);
  }
  if (ss == 1) {
    out = canvas;
  } else {
    cv::resize(canvas, out, cv::Size(width, height), 0, 0, cv::INTER_AREA);
  }
}

// ---------------------------------------------------------------------------------------------
// Expert

namespace {

constexpr int kSettleFrames = 4;

class ExpertRun {
 public:
  ExpertRun(const Sim& sim, const TaskSpec& task, const SimState& start) : sim_(sim), task_(task), s_(start) {
    record();
  }

  bool out_of_time() const { return static_cast<int>(demo_.states.size()) >= sim_.config().max_frames; }
  const SimState& state() const { return s_; }
  Vec2 ee() const { return sim_.fk(s_.q); }

  void move_to(Vec2 target, double speed = 0.025) {
    for (int guard = 0; guard < 400 && !out_of_time(); ++guard) {
      const Vec2 e = ee();
      double dx = target.x - e.x, dy = target.y - e.y;
      const double d = std::hypot(dx, dy);
      if (d < 2e-3) return;
      if (d > speed) {
        dx *= speed / d;
        dy *= speed / d;
      }
      const std::vector<double> a = sim_.ik({e.x + dx, e.y + dy}, s_.q);
      const Vec2 reached = sim_.fk(a);
      sim_.step_joints(s_, a, s_.gripper);
      record();
      if (dist(reached, e) < 1e-5) return;  // unreachable: stuck
    }
  }
  // Arrive, settle, then close: a short pause before every grasp, as a teleoperator makes. A
  // policy that predicts the closing frame a little early still closes on the target.
  void grasp() {
    hold(kSettleFrames);
    gripper_to(1.0);
  }
  void gripper_to(double g, int frames = 3) {
    const double g0 = s_.gripper;
    for (int k = 1; k <= frames && !out_of_time(); ++k) {
      sim_.step_joints(s_, s_.q, g0 + (g - g0) * k / frames);
      record();
    }
  }
  void hold(int frames) {
    for (int k = 0; k < frames && !out_of_time(); ++k) {
      sim_.step_joints(s_, s_.q, s_.gripper);
      record();
    }
  }
  Demo finish() {
    demo_.success = Sim::success(task_, s_);
    return std::move(demo_);
  }

 private:
  void record() {
    demo_.states.push_back(s_);
    demo_.actions.push_back(sim_.action_of(s_));
  }

  const Sim& sim_;
  const TaskSpec& task_;
  SimState s_;
  Demo demo_;
};

}  // namespace

Demo run_expert(const Sim& sim, const TaskSpec& task, const SimState& start) {
  ExpertRun r(sim, task, start);
  if (r.state().gripper > 0.01) r.gripper_to(0.0);
  switch (task.group) {
    case TaskGroup::kDrawer: {
      r.move_to(drawer_handle(r.state().drawer));
      r.grasp();
      const double goal = task.direction > 0 ? 0.145 : 0.0;
      r.move_to(drawer_handle(goal), 0.02);
      r.gripper_to(0.0);
      break;
    }
    case TaskGroup::kCabinet: {
      r.move_to(door_handle(r.state().door));
      r.grasp();
      const double goal = task.direction < 0 ? 0.0 : kDoorMax;
      r.move_to(door_handle(goal), 0.02);
      r.gripper_to(0.0);
      break;
    }
    case TaskGroup::kLight: {
      r.move_to(kButton);
      r.grasp();
      r.gripper_to(0.0);
      break;
    }
    case TaskGroup::kPick: {
      r.move_to(r.state().blocks[task.block]);
      r.grasp();
      r.move_to(kPad);
      r.gripper_to(0.0);
      break;
    }
    case TaskGroup::kPush: {
      const Vec2 b = r.state().blocks[task.block];
      const double contact = kFistRadius + kBlockHalf;
      r.move_to({b.x - task.direction * (contact + 0.035), b.y});
      r.grasp();
      const double block_goal = task.direction < 0 ? 0.21 : 0.79;
      r.move_to({block_goal - task.direction * contact, b.y}, 0.02);
      r.gripper_to(0.0);
      break;
    }
  }
  r.hold(3);
  return r.finish();
}

}  // namespace covar::data
