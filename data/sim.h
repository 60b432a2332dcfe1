// The embedded robot benchmark (DESIGN §3): a top-down 2D tabletop with a kinematic planar arm.
//
// World frame: the table is the unit square, x to the right, y away from the arm; the arm base
// sits at (0.5, 0). Images show the table from above with y = 1 at the top row.
//
// Contact model (simple on purpose, so the scripted expert is robust):
//  - the arm is kinematic: a frame's action (absolute joint positions + gripper in [0, 1])
//    is clamped to the joint limits and reached in a few linear substeps;
//  - an OPEN gripper straddles blocks (no contact); a CLOSED empty gripper is a disc that
//    pushes blocks out of its way (blocks push each other too);
//  - closing the gripper (command crossing 0.5 upwards) grasps, in this order, a block under
//    it, the drawer handle, the cabinet door handle, or presses the button (toggling the
//    light). A grasped block follows the end effector; a grasped handle drags its drawer or
//    door along the slide axis within its range. Opening the gripper releases.
//
// Everything is a pure function of the seed: scenes come from CounterRng(seed, kSim, ...).
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>

namespace cv {
class Mat;
}

namespace covar {
class ConfigNode;
}

namespace covar::data {

struct SimConfig {
  int joints = 3;        // revolute joints of the planar arm, 3..8 (6 gives L = 7)
  double reach = 0.9;    // sum of the link lengths (table units)
  int substeps = 4;      // physics substeps per frame (minimum; more for large moves)
  int max_frames = 160;  // expert episode cap
  // What an action commands (docs/datasets.md, "Action spaces"), as robosuite's joint-position
  // and operational-space position controllers do:
  //  - "joint": (q (J), gripper), absolute joint positions;
  //  - "ee": (x, y, gripper), the end effector's absolute table position, reached by IK from the
  //    current joints (Sim::ik). L = 3 whatever J is.
  std::string action_space = "joint";
  // How episodes' initial scenes are drawn (docs/datasets.md, "Scenes"):
  //  - "per_task" (default): every task draws its own scenes;
  //  - "shared": episode k of every task starts from the same scene where the task allows it
  //    (the arm, the blocks, the drawer, door and light; a task's own precondition, such as a
  //    closed drawer for "open the drawer", and a push's clear path are then drawn for it), so
  //    a layout is demonstrated with every block as the target, as LIBERO-Goal shows one scene
  //    with several goals, and only the instruction tells the demos apart.
  std::string scenes = "per_task";
};
void read_config(const ConfigNode& n, SimConfig& c);

struct Vec2 {
  double x = 0, y = 0;
};

// Fixed layout (table units).
namespace layout {
inline constexpr double kBaseX = 0.5, kBaseY = 0.0;
inline constexpr double kBlockHalf = 0.03;                   // blocks are squares, contact as discs of this radius
inline constexpr double kFistRadius = 0.025;                 // closed gripper disc
inline constexpr double kGraspRadius = 0.035;                // block / handle capture distance
inline constexpr double kDrawerX0 = 0.16, kDrawerX1 = 0.40;  // drawer body x range
inline constexpr double kDrawerFront = 0.78;                 // front face y when closed
inline constexpr double kDrawerMax = 0.16;                   // full opening
inline constexpr double kDoorY = 0.72;                       // cabinet front (door handle) y
inline constexpr double kCabinetX0 = 0.56, kCabinetX1 = 0.90;
inline constexpr double kDoorWidth = 0.17;  // door panel width; slides over [0, kDoorMax]
inline constexpr double kDoorMax = 0.17;
inline constexpr Vec2 kButton{0.80, 0.15};
inline constexpr double kButtonRadius = 0.04;
inline constexpr Vec2 kLight{0.92, 0.30};
inline constexpr Vec2 kPad{0.18, 0.17};
inline constexpr double kPadHalf = 0.06;
}  // namespace layout

enum class Held : int { kNone = -1, kBlock0 = 0, kBlock1 = 1, kBlock2 = 2, kDrawer = 3, kDoor = 4 };

// The full simulator state; to_vector()/from_vector() flatten it (stored per frame as
// `data/demo_N/states`). Layout: [q (J), gripper, held, blocks x0 y0 x1 y1 x2 y2, drawer, door,
// light], D = J + 11.
struct SimState {
  std::vector<double> q;  // (J) joint positions (rad)
  double gripper = 0;     // 0 open .. 1 closed
  Held held = Held::kNone;
  std::array<Vec2, 3> blocks;  // red, green, blue
  double drawer = 0;           // opening in [0, kDrawerMax]
  double door = 0;             // door offset in [0, kDoorMax] (0 = left, covers the left half)
  bool light = false;

  std::vector<double> to_vector() const;
  static SimState from_vector(const std::vector<double>& v, int joints);
};
inline int state_dim(int joints) {
  return joints + 11;
}

// Task groups and tasks.
enum class TaskGroup { kDrawer, kCabinet, kLight, kPick, kPush };
const char* group_name(TaskGroup g);

struct TaskSpec {
  std::string name;  // "open_drawer", "push_red_block_left", ...
  TaskGroup group;
  int block = -1;     // pick / push: which block
  int direction = 0;  // drawer: +1 open / -1 close; cabinet, push: -1 left / +1 right; light: +1 on
  std::vector<std::string> train_instructions;  // paraphrases used in demos
  // Held out for evaluation: new orders and combinations of words that all occur in the training
  // phrasings (the word-level text encoder, learned from the demos, cannot read a word it never
  // saw; tested in tests/data/test_sim.cpp).
  std::vector<std::string> eval_instructions;
};
// All 15 tasks, in a fixed order (their index is stable).
const std::vector<TaskSpec>& all_tasks();
// By name; fails with the list of valid names.
const TaskSpec& find_task(const std::string& name);
// Names or group names ("drawer", "pick", ...) -> task names, in all_tasks() order.
std::vector<std::string> expand_tasks(const std::vector<std::string>& names_or_groups);
// Group of a task name from another dataset (CALVIN names too); "other" when unknown.
std::string group_of_task_name(const std::string& name);

class Sim {
 public:
  explicit Sim(SimConfig cfg = {});
  const SimConfig& config() const { return cfg_; }
  int joints() const { return cfg_.joints; }
  int action_dim() const { return ee_actions() ? 3 : cfg_.joints + 1; }
  bool ee_actions() const { return cfg_.action_space == "ee"; }
  // The action that holds the arm where it is: (q, gripper) or (fk(q), gripper). Row 0 of a
  // clip (a0) is this at the clip's first frame.
  std::vector<double> action_of(const SimState& s) const;

  // Link lengths and limits.
  const std::vector<double>& links() const { return links_; }
  double q_lo(int j) const { return lo_[j]; }
  double q_hi(int j) const { return hi_[j]; }
  std::vector<double> rest_pose() const;

  // Forward kinematics: joint positions (J+1 points, base first; the last is the end effector).
  std::vector<Vec2> fk_points(const std::vector<double>& q) const;
  Vec2 fk(const std::vector<double>& q) const { return fk_points(q).back(); }
  // Damped least squares from q_start towards an end-effector position; returns joint targets
  // within limits (as close as reachable).
  std::vector<double> ik(Vec2 target, const std::vector<double>& q_start) const;

  // A random scene satisfying the task's preconditions. Pure function of (seed, task, episode,
  // attempt).
  SimState reset(const TaskSpec& task, uint64_t seed, uint64_t episode, uint32_t attempt) const;

  // One control frame: the arm moves to the action (config().action_space) with contact
  // substeps; an "ee" action is first solved to joint targets by ik() from s.q.
  void step(SimState& s, const std::vector<double>& action) const;
  // The same with joint targets (J) and a gripper command, whatever the action space.
  void step_joints(SimState& s, const std::vector<double>& q_target, double gripper) const;

  static bool success(const TaskSpec& task, const SimState& s);

  // Renders an RGB image (H, W, 3) uint8, upright (row 0 = far edge of the table).
  void render(const SimState& s, int height, int width, cv::Mat& out_rgb) const;

 private:
  void substep(SimState& s, const std::vector<double>& q, double g_prev, double g) const;

  SimConfig cfg_;
  std::vector<double> links_, lo_, hi_;
};

// World -> pixel (column, row) for an image of the given size (row 0 = y 1).
inline Vec2 world_to_pixel(Vec2 p, int height, int width) {
  return {p.x * width, (1.0 - p.y) * height};
}

// A demo: frames 0..N-1 with actions[t] = sim.action_of(states[t]), the arm's (q, gripper) or
// (end effector, gripper) at frame t (so actions[0] is the initial arm state a0), and states[t]
// the full state at frame t.
struct Demo {
  std::vector<SimState> states;              // (N)
  std::vector<std::vector<double>> actions;  // (N, L)
  bool success = false;
};

// The scripted expert from a start state: Cartesian straight lines solved by IK, gripper
// ramps. Stops once the task succeeds (plus a few hold frames) or at max_frames.
Demo run_expert(const Sim& sim, const TaskSpec& task, const SimState& start);

}  // namespace covar::data
