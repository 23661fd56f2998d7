// File handling of the CUDA host program (plain C++17, no CUDA): reads an export folder
// (quant_params.h, weights.i8, plane_*.f32 and, format 2, synth_*.f32; layout in
// pipeline/formats/export.py), the binary input
// file and writes outputs and timing JSON atomically. Tested without a GPU via `qtp_infer --dry-run`.
//
// Input file  (written by infer_cuda/kernel.py::write_input): bytes 0-7 the packing's magic,
// bytes 8-15 uint64 n, then n records (docs/contract.md, "Packed inputs"):
//   "QTPIN32\0"  6 x float32 (u, v, h2x, h2y, d2x, d2y)            24 bytes
//   "QTPIN16\0"  6 x binary16                                     12 bytes
//   "QTPINU16"   u, v float32, then h2x, h2y, d2x, d2y uint16 unorm  16 bytes
//   "QTPINDIR"   u, v, wo (x, y, z), wi (x, y, z) float32            32 bytes
// Output file: bytes 0-7 "QTPOUT32", bytes 8-15 uint64 n, then n x 3 float32 (r, g, b).
// (sha256 checks of the export are done by the Python loader that calls this program.)
#pragma once

#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <map>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace qtp_host {

// Packings: 0 fp32, 1 fp16, 2 unorm16, 3 dirs (the order of pipeline/reference.py PACKINGS).
constexpr int kPackings = 4;
constexpr char kInputMagic[kPackings][8] = {{'Q', 'T', 'P', 'I', 'N', '3', '2', '\0'},
                                            {'Q', 'T', 'P', 'I', 'N', '1', '6', '\0'},
                                            {'Q', 'T', 'P', 'I', 'N', 'U', '1', '6'},
                                            {'Q', 'T', 'P', 'I', 'N', 'D', 'I', 'R'}};
constexpr uint64_t kRecordBytes[kPackings] = {24, 12, 16, 32};
constexpr const char* kPackingName[kPackings] = {"fp32", "fp16", "unorm16", "dirs"};
constexpr char kOutputMagic[8] = {'Q', 'T', 'P', 'O', 'U', 'T', '3', '2'};

struct Error : std::runtime_error {
    using std::runtime_error::runtime_error;
};

inline std::vector<uint8_t> read_file(const std::string& path) {
    std::ifstream f(path, std::ios::binary);
    if (!f) throw Error(path + ": cannot open (missing?)");
    std::vector<uint8_t> data((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    if (f.bad()) throw Error(path + ": read error");
    return data;
}

// Writes to path.tmp-<pid-ish> then renames: a reader never sees a partial file.
inline void write_file_atomic(const std::string& path, const void* data, size_t size) {
    const std::string tmp = path + ".tmp-qtp";
    {
        std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
        if (!f) throw Error(tmp + ": cannot create");
        f.write(static_cast<const char*>(data), static_cast<std::streamsize>(size));
        f.flush();
        if (!f) throw Error(tmp + ": write error");
    }
    if (std::rename(tmp.c_str(), path.c_str()) != 0) throw Error(path + ": cannot rename from " + tmp);
}

// `#define NAME VALUE` lines of the generated quant_params.h (integers, hex words with a u suffix).
inline std::map<std::string, uint64_t> parse_defines(const std::string& text, const std::string& path) {
    std::map<std::string, uint64_t> out;
    std::istringstream in(text);
    std::string line;
    int lineno = 0;
    while (std::getline(in, line)) {
        ++lineno;
        std::istringstream ls(line);
        std::string hash, name, value;
        if (!(ls >> hash) || hash != "#define") continue;
        if (!(ls >> name)) continue;
        if (!(ls >> value)) continue;  // the include guard has no value
        if (!value.empty() && (value.back() == 'u' || value.back() == 'U')) value.pop_back();
        try {
            size_t used = 0;
            const uint64_t v = std::stoull(value, &used, 0);
            if (used != value.size()) throw std::invalid_argument("trailing characters");
            out[name] = v;
        } catch (const std::exception&) {
            throw Error(path + ":" + std::to_string(lineno) + ": cannot parse value '" + value + "' of " + name);
        }
    }
    return out;
}

inline uint64_t need(const std::map<std::string, uint64_t>& d, const std::string& key, const std::string& path) {
    auto it = d.find(key);
    if (it == d.end()) throw Error(path + ": lacks #define " + key);
    return it->second;
}

inline float bits_to_float(uint64_t bits) {
    const uint32_t b = static_cast<uint32_t>(bits);
    float f;
    std::memcpy(&f, &b, 4);
    return f;
}

struct HostPlane {
    std::vector<float> data;  // [2][rows][cols][4]
    int rows = 0, cols = 0;
};

struct HostModel {
    int sizes[5] = {0, 0, 0, 0, 0};
    std::vector<int8_t> weights;
    HostPlane plane[3];  // u, h, d
    float inv_s_in[4] = {0, 0, 0, 0};
    float deq[4][64] = {};           // deq[l][o]: output row o of layer l (formats 1-3: the layer's one value)
    uint32_t inv_s_in_bits[4] = {0, 0, 0, 0};
    uint32_t deq_bits[4][64] = {};
    int out_space = 0;  // QTP_OUTPUT_SPACE: 0 linear, 1 log1p, 2 sqrt
    int out_qmax = 127; // the output layer input's clamp: 2^(QTP_IN_BITS_3 - 1) - 1 (format 3)
    int version = 1;
    // Format 2: synthesis of U (docs/synthesis.md).
    HostPlane synth_g;              // Gaussianized U, U's shape
    std::vector<float> synth_lut;   // [8][synth_lut_size]
    std::vector<float> synth_off;   // [synth_n][2]
    int synth_lut_size = 0, synth_n = 0;
    uint32_t synth_tile_scale_bits = 0;
    float synth_tile_scale = 0.0f;
};

inline std::vector<float> read_floats(const std::string& path, uint64_t count) {
    const std::vector<uint8_t> b = read_file(path);
    if (b.size() != count * 4)
        throw Error(path + ": " + std::to_string(b.size()) + " bytes, expected " + std::to_string(count * 4));
    std::vector<float> f(count);
    std::memcpy(f.data(), b.data(), b.size());
    return f;
}

inline HostModel load_export(const std::string& dir) {
    HostModel m;
    const std::string hpath = dir + "/quant_params.h";
    const std::vector<uint8_t> htext = read_file(hpath);
    const auto d = parse_defines(std::string(htext.begin(), htext.end()), hpath);
    const uint64_t version = need(d, "QTP_FORMAT_VERSION", hpath);
    if (version < 1 || version > 4) throw Error(hpath + ": QTP_FORMAT_VERSION is not 1, 2, 3 or 4");
    m.version = static_cast<int>(version);
    if (need(d, "QTP_NUM_LAYERS", hpath) != 4) throw Error(hpath + ": QTP_NUM_LAYERS is not 4");
    for (int l = 0; l < 5; ++l) m.sizes[l] = static_cast<int>(need(d, "QTP_SIZE_" + std::to_string(l), hpath));
    const int hid = m.sizes[1];
    const bool width_ok = hid == 16 || hid == 32 || hid == 64;
    if (m.sizes[0] != 24 || !width_ok || m.sizes[2] != hid || m.sizes[3] != hid || m.sizes[4] != 3)
        throw Error(hpath + ": layer sizes " + std::to_string(m.sizes[0]) + "-" + std::to_string(m.sizes[1]) + "-" +
                    std::to_string(m.sizes[2]) + "-" + std::to_string(m.sizes[3]) + "-" + std::to_string(m.sizes[4]) +
                    ": this kernel is compiled for 24-H-H-H-3 with H in {16, 32, 64}");
    const uint64_t expect_bytes = static_cast<uint64_t>(24 * hid + 2 * hid * hid + 3 * hid);
    for (int l = 0; l < 4; ++l) {
        m.inv_s_in_bits[l] = static_cast<uint32_t>(need(d, "QTP_INV_S_IN_" + std::to_string(l) + "_BITS", hpath));
        m.inv_s_in[l] = bits_to_float(m.inv_s_in_bits[l]);
        if (!(m.inv_s_in[l] > 0.0f && m.inv_s_in[l] < 3.4e38f))
            throw Error(hpath + ": layer " + std::to_string(l) + " input scale is not finite and positive");
        // Format 4: QTP_DEQ_<l>_<o>_BITS per output row o; before, QTP_DEQ_<l>_BITS for every row.
        for (int o = 0; o < m.sizes[l + 1]; ++o) {
            const std::string key = "QTP_DEQ_" + std::to_string(l) + (version >= 4 ? "_" + std::to_string(o) : "") + "_BITS";
            m.deq_bits[l][o] = static_cast<uint32_t>(need(d, key, hpath));
            m.deq[l][o] = bits_to_float(m.deq_bits[l][o]);
            if (!(m.deq[l][o] > 0.0f && m.deq[l][o] < 3.4e38f))
                throw Error(hpath + ": " + key + " is not a finite positive float");
        }
    }
    // Format 3: each layer input's bits, 8 but for the output layer's (9 to 12 for a wide one).
    if (version >= 3) {
        for (int l = 0; l < 4; ++l) {
            const uint64_t bits = need(d, "QTP_IN_BITS_" + std::to_string(l), hpath);
            if (l < 3 ? bits != 8 : (bits < 8 || bits > 12))
                throw Error(hpath + ": QTP_IN_BITS_" + std::to_string(l) + " " + std::to_string(bits) +
                            (l < 3 ? " is not 8" : " is not in 8..12"));
            if (l == 3) m.out_qmax = (1 << (bits - 1)) - 1;
        }
    }
    // QTP_OUTPUT_SPACE (0 linear, 1 log1p, 2 sqrt); exports before it have QTP_OUTPUT_LOG1P only,
    // and a sqrt export leaves that one out, so that an older reader refuses it.
    if (d.count("QTP_OUTPUT_SPACE")) {
        const uint64_t space = d.at("QTP_OUTPUT_SPACE");
        if (space > 2) throw Error(hpath + ": QTP_OUTPUT_SPACE " + std::to_string(space) + " is not 0, 1 or 2");
        m.out_space = static_cast<int>(space);
    } else {
        m.out_space = need(d, "QTP_OUTPUT_LOG1P", hpath) ? 1 : 0;
    }

    const std::string wpath = dir + "/weights.i8";
    const std::vector<uint8_t> w = read_file(wpath);
    const uint64_t wbytes = need(d, "QTP_WEIGHT_BYTES", hpath);
    if (w.size() != wbytes || wbytes != expect_bytes)
        throw Error(wpath + ": " + std::to_string(w.size()) + " bytes, expected " + std::to_string(expect_bytes) +
                    " (QTP_WEIGHT_BYTES " + std::to_string(wbytes) + ")");
    m.weights.assign(w.begin(), w.end());

    const char* names[3] = {"U", "H", "D"};
    const char* files[3] = {"plane_u.f32", "plane_h.f32", "plane_d.f32"};
    for (int k = 0; k < 3; ++k) {
        const std::string P = names[k];
        const uint64_t c = need(d, "QTP_PLANE_" + P + "_CHANNELS", hpath);
        const uint64_t r = need(d, "QTP_PLANE_" + P + "_ROWS", hpath);
        const uint64_t cc = need(d, "QTP_PLANE_" + P + "_COLS", hpath);
        if (c != 8 || r < 1 || cc < 1 || r * cc > (1u << 26))
            throw Error(hpath + ": plane " + P + " shape [" + std::to_string(c) + "," + std::to_string(r) + "," +
                        std::to_string(cc) + "] is not supported (8 channels, rows*cols < 2^26)");
        const std::string ppath = dir + "/" + files[k];
        const std::vector<uint8_t> p = read_file(ppath);
        if (p.size() != c * r * cc * 4)
            throw Error(ppath + ": " + std::to_string(p.size()) + " bytes, expected " + std::to_string(c * r * cc * 4));
        m.plane[k].rows = static_cast<int>(r);
        m.plane[k].cols = static_cast<int>(cc);
        m.plane[k].data.resize(p.size() / 4);
        std::memcpy(m.plane[k].data.data(), p.data(), p.size());
    }
    if (m.version >= 2) {
        const uint64_t lut = need(d, "QTP_SYNTH_LUT_SIZE", hpath), n = need(d, "QTP_SYNTH_OFFSETS", hpath);
        if (lut < 2 || lut > 65536 || n < 1 || n > (1u << 20) || (n & (n - 1)))
            throw Error(hpath + ": synthesis table sizes " + std::to_string(lut) + "/" + std::to_string(n) +
                        " are out of range (LUT 2..65536, offsets a power of two up to 2^20)");
        m.synth_lut_size = static_cast<int>(lut);
        m.synth_n = static_cast<int>(n);
        m.synth_tile_scale_bits = static_cast<uint32_t>(need(d, "QTP_SYNTH_TILE_SCALE_BITS", hpath));
        m.synth_tile_scale = bits_to_float(m.synth_tile_scale_bits);
        if (!(m.synth_tile_scale > 0.0f && m.synth_tile_scale <= 64.0f))
            throw Error(hpath + ": QTP_SYNTH_TILE_SCALE_BITS is not a tile scale in (0, 64]");
        const HostPlane& u = m.plane[0];
        m.synth_g.rows = u.rows;
        m.synth_g.cols = u.cols;
        m.synth_g.data = read_floats(dir + "/synth_u.f32", u.data.size());
        m.synth_lut = read_floats(dir + "/synth_lut.f32", 8 * lut);
        m.synth_off = read_floats(dir + "/synth_offsets.f32", 2 * n);
        for (float o : m.synth_off)
            if (!(o >= 0.0f && o < 1.0f)) throw Error(dir + "/synth_offsets.f32: an offset is outside [0, 1)");
    }
    return m;
}

// The packed records of an input file and their packing (0 fp32, 1 fp16, 2 unorm16).
inline std::vector<uint8_t> read_input(const std::string& path, uint64_t& n, int& packing) {
    const std::vector<uint8_t> b = read_file(path);
    packing = -1;
    for (int k = 0; k < kPackings && b.size() >= 16; ++k)
        if (std::memcmp(b.data(), kInputMagic[k], 8) == 0) packing = k;
    if (packing < 0)
        throw Error(path + ": not a qtp_infer input file (magic QTPIN32, QTPIN16, QTPINU16 or QTPINDIR; or shorter than 16 bytes)");
    std::memcpy(&n, b.data() + 8, 8);
    const uint64_t rec = kRecordBytes[packing];
    if (n > (uint64_t(1) << 34) || b.size() != 16 + n * rec)
        throw Error(path + ": " + std::to_string(b.size()) + " bytes for n = " + std::to_string(n) + " " +
                    kPackingName[packing] + " samples, expected " + std::to_string(16 + n * rec));
    return std::vector<uint8_t>(b.begin() + 16, b.end());
}

inline void write_output(const std::string& path, const std::vector<float>& rgb) {
    const uint64_t n = rgb.size() / 3;
    std::vector<uint8_t> b(16 + rgb.size() * 4);
    std::memcpy(b.data(), kOutputMagic, 8);
    std::memcpy(b.data() + 8, &n, 8);
    std::memcpy(b.data() + 16, rgb.data(), rgb.size() * 4);
    write_file_atomic(path, b.data(), b.size());
}

// A string as a JSON string literal (paths may hold quotes or backslashes).
inline std::string json_string(const std::string& s) {
    std::string out = "\"";
    for (const char ch : s) {
        const unsigned char c = static_cast<unsigned char>(ch);
        if (c == '"' || c == '\\') { out += '\\'; out += ch; }
        else if (c < 0x20) { char buf[8]; std::snprintf(buf, sizeof(buf), "\\u%04x", c); out += buf; }
        else out += ch;
    }
    return out + "\"";
}

inline std::string hex32(uint32_t v) {
    char buf[16];
    std::snprintf(buf, sizeof(buf), "0x%08x", v);
    return buf;
}

}  // namespace qtp_host
