#include "comm/hostile.h"

#include <map>
#include <optional>

#include "comm/links.h"
#include "core/error.h"

namespace covar::comm::hostile {

using Clock = dds::Clock;

struct Peer::Impl {
  explicit Impl(const CommConfig& cfg)
      : s(cfg),
        guess(crypto::derive_run_keys(cfg.run_id, cfg.join_token)),
        join_w(s.writer<covar_wire_Join>(s.t_join)),
        join_r(s.reader<covar_wire_Join>(s.t_join)),
        reply_w(s.writer<covar_wire_JoinReply>(s.t_reply)),
        reply_r(s.reader<covar_wire_JoinReply>(s.t_reply)),
        params_r(s.reader<covar_wire_ParamChunk>(s.t_params)),
        grad_r(s.reader<covar_wire_GradChunk>(s.t_grad)),
        grad_w(s.writer<covar_wire_GradChunk>(s.t_grad)),
        ws_params(s.domain.participant()),
        ws_grad(s.domain.participant()),
        ws_join(s.domain.participant()),
        ws_reply(s.domain.participant()),
        pscratch(detail::kMaxSealedChunk),
        gscratch(detail::kMaxSealedChunk) {
    ws_params.attach(params_r.read_condition(), 1);
    ws_grad.attach(grad_r.read_condition(), 1);
    ws_join.attach(join_r.read_condition(), 1);
    ws_reply.attach(reply_r.read_condition(), 1);
  }
  detail::Session s;
  crypto::RunKeys guess;
  dds::Writer<covar_wire_Join> join_w;
  dds::Reader<covar_wire_Join> join_r;
  dds::Writer<covar_wire_JoinReply> reply_w;
  dds::Reader<covar_wire_JoinReply> reply_r;
  dds::Reader<covar_wire_ParamChunk> params_r;
  dds::Reader<covar_wire_GradChunk> grad_r;
  dds::Writer<covar_wire_GradChunk> grad_w;
  dds::WaitSet ws_params, ws_grad, ws_join, ws_reply;
  detail::Scratch<covar_wire_ParamChunk> pscratch;
  detail::Scratch<covar_wire_GradChunk> gscratch;
  std::optional<std::vector<uint8_t>> captured;  // sealed bytes of a gradient chunk
  // A fold topic's endpoints, made for the worker they are for.
  struct Fold {
    dds::Entity topic;
    std::unique_ptr<dds::Reader<covar_wire_GradChunk>> r;
    std::unique_ptr<dds::Writer<covar_wire_GradChunk>> w;
  };
  std::map<uint32_t, Fold> folds;
  Fold& fold(uint32_t to) {
    auto it = folds.find(to);
    if (it != folds.end()) return it->second;
    Fold f;
    f.topic = s.fold_topic(to);
    f.r = std::make_unique<dds::Reader<covar_wire_GradChunk>>(s.reader<covar_wire_GradChunk>(f.topic));
    f.w = std::make_unique<dds::Writer<covar_wire_GradChunk>>(s.writer<covar_wire_GradChunk>(f.topic));
    return folds.emplace(to, std::move(f)).first->second;
  }
  std::optional<std::vector<uint8_t>> fold_captured;
  uint32_t fold_to = 0, fold_shard = 0, fold_chunk = 0;
  uint32_t captured_shard = 0, captured_chunk = 0;
  std::vector<dds::Entity> stalled;  // readers that never take (and their QoS-ed topics' readers)
};

Peer::Peer(const CommConfig& cfg) : impl_(std::make_unique<Impl>(cfg)) {}
Peer::~Peer() = default;

bool Peer::sees_coordinator() const {
  return impl_->params_r.matched_count() > 0;
}

std::vector<uint8_t> Peer::capture_param_chunk(Millis timeout, bool* opened) {
  Impl& m = *impl_;
  const auto deadline = Clock::now() + timeout;
  dds_sample_info_t info;
  for (;;) {
    if (m.params_r.take(m.pscratch.s, info)) {
      auto b = detail::sealed_bytes(m.pscratch.s.sealed);
      std::vector<uint8_t> bytes(b.begin(), b.end());
      if (opened) {  // try its guess, as the workers open them
        crypto::Opener o(m.guess[crypto::Topic::params]);
        std::vector<uint8_t> copy = bytes;
        std::span<const uint8_t> plain;
        uint64_t seq = 0;
        *opened = o.open(copy, crypto::Ad(crypto::Topic::params).str(m.s.cfg.run_id).u32(m.pscratch.s.chunk).bytes(),
                         m.params_r.sender(info.publication_handle), plain, seq);
      }
      return bytes;
    }
    if (Clock::now() >= deadline) return {};
    m.ws_params.wait_until(deadline);
  }
}

bool Peer::capture_grad_chunk(Millis timeout) {
  Impl& m = *impl_;
  const auto deadline = Clock::now() + timeout;
  dds_sample_info_t info;
  for (;;) {
    if (m.grad_r.take(m.gscratch.s, info)) {
      auto b = detail::sealed_bytes(m.gscratch.s.sealed);
      m.captured.emplace(b.begin(), b.end());
      m.captured_shard = m.gscratch.s.shard;
      m.captured_chunk = m.gscratch.s.chunk;
      return true;
    }
    if (Clock::now() >= deadline) return false;
    m.ws_grad.wait_until(deadline);
  }
}

void Peer::replay_grad_chunk() {
  Impl& m = *impl_;
  COVAR_ASSERT(m.captured, "nothing captured");
  covar_wire_GradChunk g{};
  g.shard = m.captured_shard;
  g.chunk = m.captured_chunk;
  dds::set_str(g.run_id, m.s.cfg.run_id);
  detail::set_sealed(g.sealed, *m.captured);
  m.grad_w.write(g);
}

namespace {
// A chunk of 1e30s with a plausible header, sealed under `key` (the outsider's guess).
void write_forged_chunk(const detail::Session& s, const crypto::Key& key, crypto::Topic topic, uint32_t shard,
                        uint32_t chunk, size_t floats, dds::Writer<covar_wire_GradChunk>& w) {
  crypto::Sealer sealer(key, s.domain.guid());
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.put(uint64_t{1}).put(uint32_t{0}).put(uint64_t{1}).put(uint32_t{1}).put(uint64_t{floats});
  b.put(uint64_t{0});
  for (int i = 0; i < 9; ++i) b.put(0.0);
  std::vector<float> evil(floats, 1e30f);
  b.bytes(evil.data(), evil.size() * sizeof(float));
  sealer.seal(body, crypto::Ad(topic).str(s.cfg.run_id).u32(shard).u32(chunk).bytes(), sealed);
  covar_wire_GradChunk g{};
  g.shard = shard;
  g.chunk = chunk;
  dds::set_str(g.run_id, s.cfg.run_id);
  detail::set_sealed(g.sealed, sealed);
  w.write(g);
}
}  // namespace

void Peer::inject_grad_chunk(uint32_t shard, uint32_t chunk, size_t floats) {
  Impl& m = *impl_;
  write_forged_chunk(m.s, m.guess[crypto::Topic::grad], crypto::Topic::grad, shard, chunk, floats, m.grad_w);
}

bool Peer::capture_fold_chunk(uint32_t to, Millis timeout) {
  Impl& m = *impl_;
  Impl::Fold& f = m.fold(to);
  dds::WaitSet ws(m.s.domain.participant());
  ws.attach(f.r->read_condition(), 1);
  const auto deadline = Clock::now() + timeout;
  dds_sample_info_t info;
  for (;;) {
    if (f.r->take(m.gscratch.s, info)) {
      auto b = detail::sealed_bytes(m.gscratch.s.sealed);
      m.fold_captured.emplace(b.begin(), b.end());
      m.fold_to = to;
      m.fold_shard = m.gscratch.s.shard;
      m.fold_chunk = m.gscratch.s.chunk;
      return true;
    }
    if (Clock::now() >= deadline) return false;
    ws.wait_until(deadline);
  }
}

void Peer::replay_fold_chunk() {
  Impl& m = *impl_;
  COVAR_ASSERT(m.fold_captured, "no fold chunk captured");
  covar_wire_GradChunk g{};
  g.shard = m.fold_shard;
  g.chunk = m.fold_chunk;
  dds::set_str(g.run_id, m.s.cfg.run_id);
  detail::set_sealed(g.sealed, *m.fold_captured);
  m.fold(m.fold_to).w->write(g);
}

void Peer::inject_fold_chunk(uint32_t to, uint32_t chunk, size_t floats) {
  Impl& m = *impl_;
  write_forged_chunk(m.s, m.guess[crypto::Topic::fold], crypto::Topic::fold, to, chunk, floats, *m.fold(to).w);
}

std::string Peer::join(Millis timeout) {
  Impl& m = *impl_;
  const auto deadline = Clock::now() + timeout;
  while (m.join_w.matched_count() == 0 || m.reply_r.matched_count() == 0) {
    if (Clock::now() >= deadline) return {};
    m.ws_reply.wait_until(std::min(deadline, Clock::now() + std::chrono::milliseconds(20)));
  }
  const uint64_t nonce = crypto::random_u64();
  crypto::Sealer sealer(m.guess[crypto::Topic::join], m.s.domain.guid());
  covar_wire_Join j{};
  j.nonce = nonce;
  dds::set_str(j.run_id, m.s.cfg.run_id);
  j.protocol_version = kProtocolVersion;
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.str("hostile");
  b.put(int64_t{1}).put(uint32_t{1}).put(int32_t{-1});
  sealer.seal(body, crypto::Ad(crypto::Topic::join).str(m.s.cfg.run_id).u64(nonce).u32(kProtocolVersion).bytes(),
              sealed);
  detail::set_sealed(j.sealed, sealed);
  m.join_w.write(j);
  dds_sample_info_t info;
  for (;;) {
    detail::Scratch<covar_wire_JoinReply> r;
    while (m.reply_r.take(r.s, info))
      if (r.s.nonce == nonce) return std::string(dds::get_str(r.s.refusal)) + (r.s.sealed._length ? " [sealed]" : "");
    if (Clock::now() >= deadline) return {};
    m.ws_reply.wait_until(deadline);
  }
}

int Peer::forge_join_replies(Millis timeout, int max) {
  Impl& m = *impl_;
  const auto deadline = Clock::now() + timeout;
  crypto::Sealer sealer(m.guess[crypto::Topic::reply], m.s.domain.guid());
  int answered = 0;
  dds_sample_info_t info;
  while (answered < max) {
    detail::Scratch<covar_wire_Join> j;
    while (answered < max && m.join_r.take(j.s, info)) {
      if (m.join_r.sender(info.publication_handle) == m.s.domain.guid()) continue;  // its own
      const std::string run(dds::get_str(j.s.run_id));
      // Wait until our reply writer has matched the joiner's reader, as the coordinator does.
      const dds::Guid to = m.join_r.sender(info.publication_handle);
      while (!m.reply_w.matches_participant(to) && Clock::now() < deadline)
        m.ws_reply.wait_until(std::min(deadline, Clock::now() + std::chrono::milliseconds(5)));
      // A forged acceptance: worker id 0, a config of the attacker's choosing.
      std::vector<uint8_t> body, sealed;
      crypto::BodyWriter b(body);
      b.put(uint32_t{0}).put(uint64_t{16}).put(static_cast<uint32_t>(m.s.chunk_floats));
      b.put(uint64_t{42}).str("model = \"attacker's\"\n");
      sealer.seal(body, crypto::Ad(crypto::Topic::reply).str(run).u64(j.s.nonce).u32(kProtocolVersion).str("").bytes(),
                  sealed);
      covar_wire_JoinReply r{};
      r.nonce = j.s.nonce;
      dds::set_str(r.run_id, run);
      r.protocol_version = kProtocolVersion;
      detail::set_sealed(r.sealed, sealed);
      m.reply_w.write(r);
      // and a forged refusal
      covar_wire_JoinReply no{};
      no.nonce = j.s.nonce;
      dds::set_str(no.run_id, run);
      no.protocol_version = kProtocolVersion;
      dds::set_str(no.refusal, "go away (forged)");
      m.reply_w.write(no);
      ++answered;
    }
    if (answered >= max || Clock::now() >= deadline) break;
    m.ws_join.wait_until(deadline);
  }
  return answered;
}

void Peer::stall_readers() {
  Impl& m = *impl_;
  dds::Qos q;
  dds::Qos::reliable_keep_all(q.get(), std::chrono::milliseconds(m.s.cfg.max_blocking_ms));
  dds_qset_resource_limits(q.get(), 1, DDS_LENGTH_UNLIMITED, 1);
  for (const dds::Entity* t : {&m.s.t_params, &m.s.t_assign, &m.s.t_control, &m.s.t_reply})
    m.stalled.emplace_back(
        dds::check(dds_create_reader(m.s.subscriber.get(), t->get(), q.get(), nullptr), "create_reader"));
}

}  // namespace covar::comm::hostile
