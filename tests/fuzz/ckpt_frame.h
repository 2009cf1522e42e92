// The structured input of fuzz_checkpoint (mode 2) and the tiny stored-zip
// writer that turns it into a torch.save archive with correct CRCs, so that
// mutations of the pickle and the storages reach the checkpoint reader
// instead of stopping at the zip CRC check. Used by fuzz_checkpoint.cpp and
// make_seeds.cpp.
//
// Frame: [u32 le pickle length][pickle][u8 storage count]
//        then per storage [u32 le length][bytes]; storage i is
//        archive/data/<i>. Missing or short fields read as empty.
#pragma once
#include <esm/esm.h>

#include <string>
#include <vector>

namespace esm_fuzz {

struct CkptParts {
  std::vector<uint8_t> pickle;
  std::vector<std::vector<uint8_t>> storages;
};

inline uint32_t frame_u32(const uint8_t* d, size_t n, size_t& pos) {
  uint32_t v = 0;
  for (int k = 0; k < 4; ++k, ++pos)
    if (pos < n) v |= uint32_t(d[pos]) << (8 * k);
  return v;
}

inline CkptParts parse_frame(const uint8_t* d, size_t n) {
  CkptParts p;
  size_t pos = 0;
  auto bytes = [&](uint32_t len) {
    const size_t take = pos < n ? std::min<size_t>(len, n - pos) : 0;
    std::vector<uint8_t> v(d + pos, d + pos + take);
    pos += take;
    return v;
  };
  p.pickle = bytes(frame_u32(d, n, pos));
  const unsigned count = pos < n ? d[pos++] : 0;
  for (unsigned i = 0; i < count && pos < n; ++i) p.storages.push_back(bytes(frame_u32(d, n, pos)));
  return p;
}

inline void frame_put_u32(std::vector<uint8_t>& out, uint32_t v) {
  for (int k = 0; k < 4; ++k) out.push_back(uint8_t(v >> (8 * k)));
}

inline std::vector<uint8_t> make_frame(const CkptParts& p) {
  std::vector<uint8_t> out;
  frame_put_u32(out, uint32_t(p.pickle.size()));
  out.insert(out.end(), p.pickle.begin(), p.pickle.end());
  out.push_back(uint8_t(p.storages.size()));
  for (const auto& s : p.storages) {
    frame_put_u32(out, uint32_t(s.size()));
    out.insert(out.end(), s.begin(), s.end());
  }
  return out;
}

inline void zip_u16(std::vector<uint8_t>& o, uint32_t v) {
  o.push_back(uint8_t(v));
  o.push_back(uint8_t(v >> 8));
}

// A stored (uncompressed) zip of `entries`, in order, CRCs correct.
inline std::vector<uint8_t> make_zip(const std::vector<std::pair<std::string, std::vector<uint8_t>>>& entries) {
  std::vector<uint8_t> out, cd;
  for (const auto& e : entries) {
    const uint32_t crc = esm::crc32(e.second.data(), e.second.size());
    const uint32_t off = uint32_t(out.size()), size = uint32_t(e.second.size());
    frame_put_u32(out, 0x04034b50u);
    zip_u16(out, 20), zip_u16(out, 0), zip_u16(out, 0), zip_u16(out, 0), zip_u16(out, 0);
    frame_put_u32(out, crc), frame_put_u32(out, size), frame_put_u32(out, size);
    zip_u16(out, uint32_t(e.first.size())), zip_u16(out, 0);
    out.insert(out.end(), e.first.begin(), e.first.end());
    out.insert(out.end(), e.second.begin(), e.second.end());
    frame_put_u32(cd, 0x02014b50u);
    zip_u16(cd, 20), zip_u16(cd, 20), zip_u16(cd, 0), zip_u16(cd, 0), zip_u16(cd, 0), zip_u16(cd, 0);
    frame_put_u32(cd, crc), frame_put_u32(cd, size), frame_put_u32(cd, size);
    zip_u16(cd, uint32_t(e.first.size())), zip_u16(cd, 0), zip_u16(cd, 0), zip_u16(cd, 0), zip_u16(cd, 0);
    frame_put_u32(cd, 0), frame_put_u32(cd, off);
    cd.insert(cd.end(), e.first.begin(), e.first.end());
  }
  const uint32_t cd_off = uint32_t(out.size());
  out.insert(out.end(), cd.begin(), cd.end());
  frame_put_u32(out, 0x06054b50u);
  zip_u16(out, 0), zip_u16(out, 0), zip_u16(out, uint32_t(entries.size())), zip_u16(out, uint32_t(entries.size()));
  frame_put_u32(out, uint32_t(cd.size())), frame_put_u32(out, cd_off);
  zip_u16(out, 0);
  return out;
}

// The torch.save archive for `p`: archive/data.pkl, archive/data/<i>, archive/version.
inline std::vector<uint8_t> make_torch_zip(const CkptParts& p) {
  std::vector<std::pair<std::string, std::vector<uint8_t>>> e;
  e.emplace_back("archive/data.pkl", p.pickle);
  for (size_t i = 0; i < p.storages.size(); ++i) e.emplace_back("archive/data/" + std::to_string(i), p.storages[i]);
  e.emplace_back("archive/version", std::vector<uint8_t>{'3', '\n'});
  return make_zip(e);
}

}  // namespace esm_fuzz
