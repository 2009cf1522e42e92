// esm io: a minimal, safe interpreter for the pickles torch.save writes.
//
// It never executes anything: the pickle program only builds plain values
// (None, bool, int, float, str, bytes, list, tuple, dict) and records of
// the few globals that state dicts need (see kPickleAllowedGlobals); every
// other GLOBAL is refused by name. It supports exactly the opcodes that
// torch.save's protocol-2 pickles of state dicts and optimizer state use
// (plus the protocol 3/4 string, bytes, FRAME, MEMOIZE and STACK_GLOBAL
// forms); anything else is refused with the opcode byte and its position.
//
// Safety: every read is bounds-checked; the value, memo, stack, item and
// string sizes and the nesting depth are limited (PickleLimits). Values are
// owned by the PickleDoc, never copied (BINGET shares), and a container can
// no longer be modified once it is nested in another value, so the value
// graph is acyclic and its depth exact (a pickle that would build a cycle is
// refused; torch never writes one). Values may still be shared (one value
// reached along several paths): walk them with a depth or work budget, not
// as a tree of unbounded size (checkpoint.h only looks at the top-level
// dict, the model dict and its tensors).
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/pickle.h directly"
#endif

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <deque>
#include <memory>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

namespace esm {
namespace io {

enum class PyKind : uint8_t {
  None,
  Bool,
  Int,
  Float,
  String,   // str (UTF-8 bytes as stored)
  Bytes,    // bytes / Python 2 str
  List,
  Tuple,
  Dict,     // dict or collections.OrderedDict, insertion order, str or int keys
  Global,   // a reference to an allowed global (text = "module.name")
  Storage,  // a persistent storage id ('storage', type, key, location, numel)
  Tensor,   // torch._utils._rebuild_tensor_v2(...) record
  Object,   // the result of calling an allowed global esm does not interpret (torch.device)
};

inline const char* py_kind_name(PyKind k) {
  switch (k) {
    case PyKind::None: return "None";
    case PyKind::Bool: return "bool";
    case PyKind::Int: return "int";
    case PyKind::Float: return "float";
    case PyKind::String: return "str";
    case PyKind::Bytes: return "bytes";
    case PyKind::List: return "list";
    case PyKind::Tuple: return "tuple";
    case PyKind::Dict: return "dict";
    case PyKind::Global: return "global";
    case PyKind::Storage: return "storage";
    case PyKind::Tensor: return "tensor";
    case PyKind::Object: return "object";
  }
  return "?";
}

// The persistent id torch writes for each storage.
struct PyStorageRef {
  std::string type;      // "FloatStorage", "HalfStorage", ... (the torch.<type> global)
  std::string key;       // record name under <archive>/data/
  std::string location;  // "cpu", "cuda:0", ...
  int64_t numel = 0;     // storage size in elements
};

// _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata]).
struct PyTensorRef {
  PyStorageRef storage;
  int64_t offset = 0;           // in elements
  std::vector<int64_t> size;    // empty for a 0-dim tensor
  std::vector<int64_t> stride;  // in elements, same length as size
  bool requires_grad = false;
};

namespace detail {
struct PyDictIndex {
  std::unordered_map<std::string, std::size_t> by_str;
  std::unordered_map<int64_t, std::size_t> by_int;
};
}  // namespace detail

// One value. Containers refer to other values of the same PickleDoc.
struct PyValue {
  PyKind kind = PyKind::None;
  bool boolean = false;
  int64_t integer = 0;
  double real = 0.0;
  std::string text;                   // String / Bytes contents; Global and Object: "module.name"
  std::vector<const PyValue*> items;  // List / Tuple elements, Object arguments; Dict: k0, v0, k1, v1, ...
  std::unique_ptr<PyStorageRef> storage;  // Storage
  std::unique_ptr<PyTensorRef> tensor;    // Tensor
  int depth = 0;                          // nesting depth (0 for scalars)

  bool is(PyKind k) const { return kind == k; }
  const char* kind_name() const { return py_kind_name(kind); }
  // Number of elements (List, Tuple, Object) or of entries (Dict).
  std::size_t size() const { return kind == PyKind::Dict ? items.size() / 2 : items.size(); }
  // Dict entry i (insertion order).
  const PyValue& key(std::size_t i) const { return *items.at(2 * i); }
  const PyValue& value(std::size_t i) const { return *items.at(2 * i + 1); }
  // Dict lookup; nullptr when absent or when this is not a dict.
  const PyValue* get(const std::string& k) const {
    if (kind != PyKind::Dict || !index) return nullptr;
    auto it = index->by_str.find(k);
    return it == index->by_str.end() ? nullptr : items[2 * it->second + 1];
  }
  const PyValue* get(int64_t k) const {
    if (kind != PyKind::Dict || !index) return nullptr;
    auto it = index->by_int.find(k);
    return it == index->by_int.end() ? nullptr : items[2 * it->second + 1];
  }

  std::unique_ptr<detail::PyDictIndex> index;  // Dict only
  bool nested = false;                         // once inside another value, never modified again
};

// Configurable limits (defaults fit any real state dict with room to spare).
struct PickleLimits {
  std::size_t max_values = std::size_t(1) << 23;   // values created in total
  std::size_t max_memo = std::size_t(1) << 22;     // memo entries
  std::size_t max_stack = std::size_t(1) << 20;    // values on the stack at once
  std::size_t max_marks = 256;                     // open MARKs at once
  std::size_t max_items = std::size_t(1) << 24;    // container elements in total
  std::size_t max_string = std::size_t(1) << 28;   // bytes of one str/bytes value
  int max_depth = 64;                              // nesting depth of containers
};

// The globals a pickle may name; anything else is refused by name.
inline const std::vector<std::string>& pickle_allowed_globals() {
  static const std::vector<std::string> names = {
      "collections.OrderedDict",
      "torch._utils._rebuild_tensor_v2",
      "torch._utils._rebuild_parameter",
      "torch.DoubleStorage",
      "torch.FloatStorage",
      "torch.HalfStorage",
      "torch.BFloat16Storage",
      "torch.LongStorage",
      "torch.IntStorage",
      "torch.ShortStorage",
      "torch.CharStorage",
      "torch.ByteStorage",
      "torch.BoolStorage",
      "torch.device",
  };
  return names;
}

// The result of unpickling: owns every value; root() is what STOP returned.
class PickleDoc {
 public:
  PickleDoc() : pool_(new std::deque<PyValue>()) {}
  const PyValue& root() const {
    ESM_CHECK(root_ != nullptr);
    return *root_;
  }
  std::size_t value_count() const { return pool_->size(); }

 private:
  friend class PickleReader;
  std::unique_ptr<std::deque<PyValue>> pool_;  // stable addresses, also across moves
  const PyValue* root_ = nullptr;
};

// The interpreter. Use io::unpickle() below.
class PickleReader {
 public:
  PickleReader(const uint8_t* data, std::size_t size, const PickleLimits& limits, std::string label)
      : p_(data), n_(size), lim_(limits), label_(std::move(label)) {}

  PickleDoc run() {
    ESM_REQUIRE(p_ != nullptr || n_ == 0, ErrorCode::InvalidArgument, "unpickle: null data");
    while (true) {
      ESM_REQUIRE(pos_ < n_, ErrorCode::Format, "pickle '", label_, "': truncated (no STOP opcode after ", n_,
                  " bytes)");
      op_pos_ = pos_;
      const uint8_t op = p_[pos_++];
      switch (op) {
        case 0x80: {  // PROTO
          const uint8_t v = u8();
          if (v > 5) fail_at(ErrorCode::Unsupported, str_cat("pickle protocol ", int(v), " not supported"));
          break;
        }
        case 0x95: {  // FRAME: 8-byte length, frames are just a buffering hint
          const uint64_t len = u64le();
          if (len > n_ - pos_) fail_at(ErrorCode::Format, str_cat("FRAME of ", len, " bytes runs past the end"));
          break;
        }
        case '.': {  // STOP
          if (!marks_.empty()) fail_at(ErrorCode::Format, "STOP with an open MARK");
          if (stack_.size() != 1)
            fail_at(ErrorCode::Format, str_cat("STOP with ", stack_.size(), " values on the stack (expected 1)"));
          doc_.root_ = stack_.back();
          return std::move(doc_);
        }
        case '(':  // MARK
          if (marks_.size() >= lim_.max_marks)
            fail_at(ErrorCode::ResourceLimit, str_cat("more than ", lim_.max_marks, " nested MARKs"));
          marks_.push_back(stack_.size());
          break;
        case 'N': push(make(PyKind::None)); break;
        case 0x88:
        case 0x89: {  // NEWTRUE / NEWFALSE
          PyValue* v = make(PyKind::Bool);
          v->boolean = op == 0x88;
          push(v);
          break;
        }
        case 'J': push_int(static_cast<int32_t>(u32le())); break;  // BININT
        case 'K': push_int(u8()); break;                             // BININT1
        case 'M': push_int(u16le()); break;                          // BININT2
        case 0x8a: {                                                 // LONG1
          const uint8_t len = u8();
          if (len > 8) fail_at(ErrorCode::Unsupported, str_cat("integer of ", int(len), " bytes (more than 64 bits)"));
          const uint8_t* b = take(len);
          uint64_t u = 0;
          for (int i = 0; i < len; ++i) u |= uint64_t(b[i]) << (8 * i);
          if (len > 0 && len < 8 && (b[len - 1] & 0x80u)) u |= ~uint64_t(0) << (8 * len);  // sign-extend
          int64_t s;
          std::memcpy(&s, &u, 8);
          push_int(s);
          break;
        }
        case 'G': {  // BINFLOAT: big-endian IEEE double
          const uint8_t* b = take(8);
          uint64_t u = 0;
          for (int i = 0; i < 8; ++i) u = (u << 8) | b[i];
          PyValue* v = make(PyKind::Float);
          std::memcpy(&v->real, &u, 8);
          push(v);
          break;
        }
        case 0x8c: push_text(PyKind::String, u8()); break;    // SHORT_BINUNICODE
        case 'X': push_text(PyKind::String, u32le()); break;  // BINUNICODE
        case 0x8d: push_text(PyKind::String, u64le()); break; // BINUNICODE8
        case 'U': push_text(PyKind::Bytes, u8()); break;      // SHORT_BINSTRING
        case 'T': {                                           // BINSTRING (signed 4-byte length)
          const int32_t len = static_cast<int32_t>(u32le());
          if (len < 0) fail_at(ErrorCode::Format, "BINSTRING with a negative length");
          push_text(PyKind::Bytes, static_cast<uint64_t>(len));
          break;
        }
        case 'C': push_text(PyKind::Bytes, u8()); break;      // SHORT_BINBYTES
        case 'B': push_text(PyKind::Bytes, u32le()); break;   // BINBYTES
        case 0x8e: push_text(PyKind::Bytes, u64le()); break;  // BINBYTES8
        case '}': push(make_dict()); break;                    // EMPTY_DICT
        case ']': push(make(PyKind::List)); break;             // EMPTY_LIST
        case ')': push(make(PyKind::Tuple)); break;            // EMPTY_TUPLE
        case 'd': {                                            // DICT
          const std::size_t m = pop_mark();
          if ((stack_.size() - m) % 2 != 0) fail_at(ErrorCode::Format, "DICT with an odd number of items");
          PyValue* d = make_dict();
          for (std::size_t i = m; i < stack_.size(); i += 2) set_item(d, stack_[i], stack_[i + 1]);
          stack_.resize(m);
          push(d);
          break;
        }
        case 'l':    // LIST
        case 't': {  // TUPLE
          const std::size_t m = pop_mark();
          PyValue* v = make(op == 'l' ? PyKind::List : PyKind::Tuple);
          for (std::size_t i = m; i < stack_.size(); ++i) add_item(v, stack_[i]);
          stack_.resize(m);
          push(v);
          break;
        }
        case 0x85:
        case 0x86:
        case 0x87: {  // TUPLE1..3
          const std::size_t k = std::size_t(op - 0x84);
          if (stack_.size() < fence() + k) fail_at(ErrorCode::Format, "stack underflow");
          PyValue* v = make(PyKind::Tuple);
          for (std::size_t i = stack_.size() - k; i < stack_.size(); ++i) add_item(v, stack_[i]);
          stack_.resize(stack_.size() - k);
          push(v);
          break;
        }
        case 'a': {  // APPEND
          PyValue* x = pop();
          PyValue* list = top();
          if (list->kind != PyKind::List) fail_at(ErrorCode::Format, str_cat("APPEND to a ", list->kind_name()));
          add_item(list, x);
          break;
        }
        case 'e': {  // APPENDS
          const std::size_t m = pop_mark();
          if (m == 0 || m - 1 < fence()) fail_at(ErrorCode::Format, "APPENDS without a list");
          PyValue* list = stack_[m - 1];
          if (list->kind != PyKind::List) fail_at(ErrorCode::Format, str_cat("APPENDS to a ", list->kind_name()));
          for (std::size_t i = m; i < stack_.size(); ++i) add_item(list, stack_[i]);
          stack_.resize(m);
          break;
        }
        case 's': {  // SETITEM
          PyValue* v = pop();
          PyValue* k = pop();
          PyValue* d = top();
          if (d->kind != PyKind::Dict) fail_at(ErrorCode::Format, str_cat("SETITEM on a ", d->kind_name()));
          set_item(d, k, v);
          break;
        }
        case 'u': {  // SETITEMS
          const std::size_t m = pop_mark();
          if (m == 0 || m - 1 < fence()) fail_at(ErrorCode::Format, "SETITEMS without a dict");
          PyValue* d = stack_[m - 1];
          if (d->kind != PyKind::Dict) fail_at(ErrorCode::Format, str_cat("SETITEMS on a ", d->kind_name()));
          if ((stack_.size() - m) % 2 != 0) fail_at(ErrorCode::Format, "SETITEMS with an odd number of items");
          for (std::size_t i = m; i < stack_.size(); i += 2) set_item(d, stack_[i], stack_[i + 1]);
          stack_.resize(m);
          break;
        }
        case 'q': memo_put(u8()); break;      // BINPUT
        case 'r': memo_put(u32le()); break;   // LONG_BINPUT
        case 0x94: memo_put(memo_.size()); break;  // MEMOIZE
        case 'h': memo_get(u8()); break;      // BINGET
        case 'j': memo_get(u32le()); break;   // LONG_BINGET
        case 'c': {                           // GLOBAL "module\nname\n"
          std::string module = line();
          std::string name = line();
          push(make_global(module, name));
          break;
        }
        case 0x93: {  // STACK_GLOBAL
          PyValue* name = pop();
          PyValue* module = pop();
          if (module->kind != PyKind::String || name->kind != PyKind::String)
            fail_at(ErrorCode::Format, "STACK_GLOBAL needs two str values");
          push(make_global(module->text, name->text));
          break;
        }
        case 'R': {  // REDUCE
          PyValue* args = pop();
          PyValue* fn = pop();
          push(reduce(fn, args));
          break;
        }
        case 'Q': {  // BINPERSID
          PyValue* pid = pop();
          push(persistent_load(pid));
          break;
        }
        case 'b': {  // BUILD: OrderedDict state (e.g. state_dict()._metadata) is ignored
          PyValue* state = pop();
          PyValue* obj = top();
          if (obj->kind != PyKind::Dict)
            fail_at(ErrorCode::Unsupported, str_cat("BUILD on a ", obj->kind_name(), " not supported"));
          if (obj->nested) fail_at(ErrorCode::Unsupported, "BUILD on a value that is already nested");
          seal(state);
          break;
        }
        default:
          fail_at(ErrorCode::Unsupported, str_cat("unsupported pickle opcode 0x", hex2(op),
                                                  printable(op) ? str_cat(" ('", char(op), "')") : std::string()));
      }
    }
  }

 private:
  static bool printable(uint8_t c) { return c >= 0x20 && c < 0x7f; }
  static std::string hex2(uint8_t v) {
    static const char* d = "0123456789abcdef";
    return std::string{d[v >> 4], d[v & 15]};
  }
  // A bounded, printable rendering of bytes taken from the file, for messages.
  static std::string quoted(const std::string& s) {
    std::string out;
    for (std::size_t i = 0; i < s.size() && i < 80; ++i) {
      const uint8_t c = static_cast<uint8_t>(s[i]);
      out += printable(c) ? std::string(1, char(c)) : "\\x" + hex2(c);
    }
    if (s.size() > 80) out += "...";
    return out;
  }

  [[noreturn]] void fail_at(ErrorCode code, const std::string& what) const {
    fail(code, "pickle '", label_, "': ", what, " (opcode at byte ", op_pos_, ")");
  }

  const uint8_t* take(uint64_t k) {
    if (k > n_ - pos_) fail_at(ErrorCode::Format, str_cat("truncated: need ", k, " bytes, ", n_ - pos_, " left"));
    const uint8_t* b = p_ + pos_;
    pos_ += static_cast<std::size_t>(k);
    return b;
  }
  uint8_t u8() { return *take(1); }
  uint16_t u16le() {
    const uint8_t* b = take(2);
    return static_cast<uint16_t>(b[0] | (b[1] << 8));
  }
  uint32_t u32le() {
    const uint8_t* b = take(4);
    return uint32_t(b[0]) | (uint32_t(b[1]) << 8) | (uint32_t(b[2]) << 16) | (uint32_t(b[3]) << 24);
  }
  uint64_t u64le() {
    const uint64_t lo = u32le();
    return lo | (uint64_t(u32le()) << 32);
  }
  // A GLOBAL argument: bytes up to '\n' (at most 256).
  std::string line() {
    const std::size_t start = pos_;
    while (pos_ < n_ && p_[pos_] != '\n') {
      if (pos_ - start >= 256) fail_at(ErrorCode::Format, "GLOBAL name longer than 256 bytes");
      ++pos_;
    }
    if (pos_ >= n_) fail_at(ErrorCode::Format, "truncated GLOBAL name");
    std::string s(reinterpret_cast<const char*>(p_ + start), pos_ - start);
    ++pos_;
    return s;
  }

  PyValue* make(PyKind k) {
    if (doc_.pool_->size() >= lim_.max_values)
      fail_at(ErrorCode::ResourceLimit, str_cat("more than ", lim_.max_values, " values"));
    doc_.pool_->emplace_back();
    PyValue* v = &doc_.pool_->back();
    v->kind = k;
    return v;
  }
  PyValue* make_dict() {
    PyValue* d = make(PyKind::Dict);
    d->index.reset(new detail::PyDictIndex());
    return d;
  }
  void push(PyValue* v) {
    if (stack_.size() >= lim_.max_stack)
      fail_at(ErrorCode::ResourceLimit, str_cat("more than ", lim_.max_stack, " values on the stack"));
    stack_.push_back(v);
  }
  void push_int(int64_t x) {
    PyValue* v = make(PyKind::Int);
    v->integer = x;
    push(v);
  }
  void push_text(PyKind k, uint64_t len) {
    if (len > lim_.max_string)
      fail_at(ErrorCode::ResourceLimit, str_cat("string of ", len, " bytes (limit ", lim_.max_string, ")"));
    const uint8_t* b = take(len);
    PyValue* v = make(k);
    v->text.assign(reinterpret_cast<const char*>(b), static_cast<std::size_t>(len));
    push(v);
  }
  std::size_t fence() const { return marks_.empty() ? 0 : marks_.back(); }
  PyValue* pop() {
    if (stack_.size() <= fence()) fail_at(ErrorCode::Format, "stack underflow");
    PyValue* v = stack_.back();
    stack_.pop_back();
    return v;
  }
  PyValue* top() {
    if (stack_.size() <= fence()) fail_at(ErrorCode::Format, "stack underflow");
    return stack_.back();
  }
  // Pops the topmost MARK; returns the stack size it recorded.
  std::size_t pop_mark() {
    if (marks_.empty()) fail_at(ErrorCode::Format, "no MARK on the stack");
    const std::size_t m = marks_.back();
    marks_.pop_back();
    return m;
  }

  void memo_put(uint64_t idx) {
    PyValue* v = top();
    auto it = memo_.find(idx);
    if (it != memo_.end()) {
      it->second = v;
      return;
    }
    if (memo_.size() >= lim_.max_memo)
      fail_at(ErrorCode::ResourceLimit, str_cat("more than ", lim_.max_memo, " memo entries"));
    memo_.emplace(idx, v);
  }
  void memo_get(uint64_t idx) {
    auto it = memo_.find(idx);
    if (it == memo_.end()) fail_at(ErrorCode::Format, str_cat("memo key ", idx, " not defined"));
    push(it->second);
  }

  // Marks `v` as nested: it is final from now on.
  void seal(PyValue* v) { v->nested = true; }

  void grow(PyValue* c, const PyValue* x) {
    if (x->depth + 1 > c->depth) c->depth = x->depth + 1;
    if (c->depth > lim_.max_depth)
      fail_at(ErrorCode::ResourceLimit, str_cat("values nested more than ", lim_.max_depth, " deep"));
    if (++items_ > lim_.max_items)
      fail_at(ErrorCode::ResourceLimit, str_cat("more than ", lim_.max_items, " container items"));
  }
  void check_mutable(PyValue* c, PyValue* x) {
    if (c->nested) fail_at(ErrorCode::Unsupported, str_cat("a ", c->kind_name(),
                                                           " is modified after being nested (shared or cyclic "
                                                           "structure not supported)"));
    if (c == x) fail_at(ErrorCode::Unsupported, str_cat("a ", c->kind_name(), " contains itself"));
  }
  void add_item(PyValue* c, PyValue* x) {
    check_mutable(c, x);
    seal(x);
    grow(c, x);
    c->items.push_back(x);
  }
  void set_item(PyValue* d, PyValue* k, PyValue* v) {
    check_mutable(d, v);
    if (k->kind != PyKind::String && k->kind != PyKind::Int)
      fail_at(ErrorCode::Unsupported, str_cat("dict key of type ", k->kind_name(), " not supported"));
    seal(k);
    seal(v);
    grow(d, v);
    std::size_t slot = d->items.size() / 2;
    bool fresh = k->kind == PyKind::String ? d->index->by_str.emplace(k->text, slot).second
                                           : d->index->by_int.emplace(k->integer, slot).second;
    if (fresh) {
      d->items.push_back(k);
      d->items.push_back(v);
    } else {  // an existing key keeps its position, takes the new value (as in Python)
      slot = k->kind == PyKind::String ? d->index->by_str[k->text] : d->index->by_int[k->integer];
      d->items[2 * slot + 1] = v;
    }
  }

  PyValue* make_global(const std::string& module, const std::string& name) {
    const std::string full = module + "." + name;
    bool ok = false;
    for (const auto& g : pickle_allowed_globals()) ok = ok || g == full;
    if (!ok)
      fail_at(ErrorCode::Unsupported,
              str_cat("GLOBAL '", quoted(module), ".", quoted(name),
                      "' is not allowed (esm reads tensors, dicts, lists and plain values only; a pickled "
                      "module or other Python object cannot be loaded: save model.state_dict() instead)"));
    PyValue* v = make(PyKind::Global);
    v->text = full;
    return v;
  }

  static bool is_storage_type(const std::string& g) {
    return g.size() > 13 && g.compare(0, 6, "torch.") == 0 && g.compare(g.size() - 7, 7, "Storage") == 0;
  }

  // ('storage', torch.<T>Storage, key, location, numel)
  PyValue* persistent_load(PyValue* pid) {
    seal(pid);
    if (pid->kind != PyKind::Tuple || pid->items.size() != 5 || pid->items[0]->kind != PyKind::String ||
        pid->items[0]->text != "storage")
      fail_at(ErrorCode::Unsupported,
              str_cat("persistent id is not a ('storage', type, key, location, numel) tuple (got a ",
                      pid->kind_name(), " of ", pid->size(), " items)"));
    const PyValue* type = pid->items[1];
    const PyValue* key = pid->items[2];
    const PyValue* loc = pid->items[3];
    const PyValue* numel = pid->items[4];
    if (type->kind != PyKind::Global || !is_storage_type(type->text))
      fail_at(ErrorCode::Format, str_cat("persistent id names a ", type->kind_name(), " '", quoted(type->text),
                                         "', not a storage type"));
    if (key->kind != PyKind::String || loc->kind != PyKind::String || numel->kind != PyKind::Int ||
        numel->integer < 0)
      fail_at(ErrorCode::Format, "persistent id with a malformed key, location or size");
    PyValue* v = make(PyKind::Storage);
    v->storage.reset(new PyStorageRef());
    v->storage->type = type->text.substr(6);
    v->storage->key = key->text;
    v->storage->location = loc->text;
    v->storage->numel = numel->integer;
    return v;
  }

  static bool int_tuple(const PyValue* t, std::vector<int64_t>& out) {
    if (t->kind != PyKind::Tuple) return false;
    out.clear();
    for (const PyValue* x : t->items) {
      if (x->kind != PyKind::Int) return false;
      out.push_back(x->integer);
    }
    return true;
  }

  PyValue* reduce(PyValue* fn, PyValue* args) {
    seal(args);
    if (fn->kind != PyKind::Global)
      fail_at(ErrorCode::Unsupported, str_cat("REDUCE of a ", fn->kind_name(), " (only allowed globals can be called)"));
    if (args->kind != PyKind::Tuple) fail_at(ErrorCode::Format, str_cat("REDUCE arguments are a ", args->kind_name()));
    const std::string& f = fn->text;
    const auto& a = args->items;
    if (f == "collections.OrderedDict") {
      if (!a.empty()) fail_at(ErrorCode::Unsupported, "OrderedDict(...) with arguments not supported");
      return make_dict();
    }
    if (f == "torch._utils._rebuild_tensor_v2") {
      if (a.size() != 6 && a.size() != 7)
        fail_at(ErrorCode::Format, str_cat("_rebuild_tensor_v2 takes 6 or 7 arguments, got ", a.size()));
      auto t = std::unique_ptr<PyTensorRef>(new PyTensorRef());
      if (a[0]->kind != PyKind::Storage) fail_at(ErrorCode::Format, "_rebuild_tensor_v2: argument 1 is not a storage");
      if (a[1]->kind != PyKind::Int) fail_at(ErrorCode::Format, "_rebuild_tensor_v2: storage offset is not an int");
      if (!int_tuple(a[2], t->size) || !int_tuple(a[3], t->stride) || t->size.size() != t->stride.size())
        fail_at(ErrorCode::Format, "_rebuild_tensor_v2: size and stride must be int tuples of the same length");
      if (a[4]->kind != PyKind::Bool) fail_at(ErrorCode::Format, "_rebuild_tensor_v2: requires_grad is not a bool");
      if (a[5]->kind != PyKind::Dict) fail_at(ErrorCode::Format, "_rebuild_tensor_v2: backward_hooks is not a dict");
      if (a.size() == 7 && a[6]->kind != PyKind::None && a[6]->kind != PyKind::Dict)
        fail_at(ErrorCode::Format, "_rebuild_tensor_v2: metadata is not a dict");
      t->storage = *a[0]->storage;
      t->offset = a[1]->integer;
      t->requires_grad = a[4]->boolean;
      PyValue* v = make(PyKind::Tensor);
      v->tensor = std::move(t);
      return v;
    }
    if (f == "torch._utils._rebuild_parameter") {  // (data, requires_grad, backward_hooks)
      if (a.size() != 3 || a[0]->kind != PyKind::Tensor || a[1]->kind != PyKind::Bool)
        fail_at(ErrorCode::Format, "_rebuild_parameter needs (tensor, bool, hooks)");
      PyValue* v = make(PyKind::Tensor);
      v->tensor.reset(new PyTensorRef(*a[0]->tensor));
      v->tensor->requires_grad = a[1]->boolean;
      return v;
    }
    if (f == "torch.device") {  // ('cuda', 0) / ('cpu',) / ('cuda:0',): recorded, not interpreted
      if (a.empty() || a.size() > 2 || a[0]->kind != PyKind::String)
        fail_at(ErrorCode::Format, "torch.device needs (str[, int])");
      PyValue* v = make(PyKind::Object);
      v->text = f;
      for (const PyValue* x : a) v->items.push_back(x);
      v->depth = args->depth;
      return v;
    }
    fail_at(ErrorCode::Unsupported, str_cat("REDUCE of '", f, "' not supported"));
  }

  const uint8_t* p_;
  std::size_t n_;
  std::size_t pos_ = 0, op_pos_ = 0;
  PickleLimits lim_;
  std::string label_;
  PickleDoc doc_;
  std::vector<PyValue*> stack_;
  std::vector<std::size_t> marks_;
  std::unordered_map<uint64_t, PyValue*> memo_;
  std::size_t items_ = 0;
};

// Interprets the pickle in [data, data + size). `label` names it in errors.
inline PickleDoc unpickle(const void* data, std::size_t size, const PickleLimits& limits = PickleLimits(),
                          const std::string& label = "<memory>") {
  return PickleReader(static_cast<const uint8_t*>(data), size, limits, label).run();
}

}  // namespace io
}  // namespace esm
