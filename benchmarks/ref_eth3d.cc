// The ETH3D multi-view evaluation program's procedure, restated for benchmarks/bench_eval.py as the
// speed reference for `gomvs eval --eth3d` (the official binary needs PCL or conan to build and is
// not installed here). Written from the published algorithm (shared/reference/evaluation.md 2.3),
// with the same data structures and loops as ETH3DMultiViewEvaluation, so its run time stands for
// the official one:
// - scans moved to the global frame (float), one merged GT cloud;
// - completeness: a nanoflann KD-tree over the reconstruction (the current official code uses
//   nanoflann; older releases PCL's FLANN tree), a 1-NN search per GT point in an OpenMP loop with
//   the cell updates in critical sections, cells in std::unordered_map<tuple<int,int,int>> for the
//   two shifted voxel grids;
// - accuracy: per scan a 2048 x 1024 azimuth/inclination grid of vectors of scan points; per
//   reconstruction point and scan the box of grid cells its beam can touch, the float beam test on
//   each candidate with the early exit at the smallest tolerance; per-point cell lookups in the
//   unordered_maps; cell averages as the official code forms them.
// Output: the official stdout block (Tolerances / Completenesses / Accuracies / F1-scores).
// No visualisation files are written (the official default).
//
// Build: g++ -O3 -DNDEBUG -fopenmp -o ref_eth3d ref_eth3d.cc   (needs nanoflann.hpp: Debian
// libnanoflann-dev). Usage: ref_eth3d REC.ply scan_alignment.mlp tol1,tol2,...

#include <nanoflann.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <tuple>
#include <unordered_map>
#include <vector>

static double Now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

struct P3 {
  float x, y, z;
};

struct TupleHash {
  // the official util.h's hash: boost's hash_combine over the three ints, from seed 0
  size_t operator()(const std::tuple<int, int, int>& t) const {
    size_t h = 0;
    h ^= std::hash<int>()(std::get<0>(t)) + 0x9e3779b9 + (h << 6) + (h >> 2);
    h ^= std::hash<int>()(std::get<1>(t)) + 0x9e3779b9 + (h << 6) + (h >> 2);
    h ^= std::hash<int>()(std::get<2>(t)) + 0x9e3779b9 + (h << 6) + (h >> 2);
    return h;
  }
};
typedef std::tuple<int, int, int> Key;

// Binary little-endian or ASCII PLY, vertex x y z as float or double, other properties skipped.
static std::vector<P3> ReadPly(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) {
    std::cerr << "cannot read " << path << "\n";
    exit(2);
  }
  std::string line;
  bool binary = false, in_vertex = false;
  size_t n = 0, stride = 0;
  int off[3] = {-1, -1, -1};
  bool dbl[3] = {false, false, false};
  while (std::getline(f, line)) {
    std::istringstream ls(line);
    std::string w;
    ls >> w;
    if (w == "format") {
      std::string fmt;
      ls >> fmt;
      binary = fmt == "binary_little_endian";
    } else if (w == "element") {
      std::string name;
      ls >> name;
      in_vertex = name == "vertex";
      if (in_vertex) ls >> n;
    } else if (w == "property" && in_vertex) {
      std::string type, name;
      ls >> type >> name;
      size_t size = (type == "double" || type == "float64") ? 8
                    : (type == "float" || type == "float32" || type == "int" || type == "uint" ||
                       type == "int32" || type == "uint32")
                        ? 4
                    : (type == "short" || type == "ushort" || type == "int16" || type == "uint16") ? 2
                                                                                                  : 1;
      int axis = name == "x" ? 0 : name == "y" ? 1 : name == "z" ? 2 : -1;
      if (axis >= 0) {
        off[axis] = static_cast<int>(stride);
        dbl[axis] = size == 8;
      }
      stride += size;
    } else if (w == "end_header") {
      break;
    }
  }
  std::vector<P3> out(n);
  if (binary) {
    std::vector<char> buf(n * stride);
    f.read(buf.data(), buf.size());
    for (size_t i = 0; i < n; ++i) {
      float v[3];
      for (int a = 0; a < 3; ++a) {
        const char* src = buf.data() + i * stride + off[a];
        if (dbl[a]) {
          double d;
          memcpy(&d, src, 8);
          v[a] = static_cast<float>(d);
        } else {
          memcpy(&v[a], src, 4);
        }
      }
      out[i] = {v[0], v[1], v[2]};
    }
  } else {
    for (size_t i = 0; i < n; ++i) f >> out[i].x >> out[i].y >> out[i].z;
  }
  return out;
}

// The first <MeshGroup>'s meshes: (PLY path, row-major global_T_mesh as float).
static std::vector<std::pair<std::string, std::vector<float>>> ReadMlp(const std::string& path) {
  std::ifstream f(path);
  std::stringstream ss;
  ss << f.rdbuf();
  std::string text = ss.str();
  std::string dir = path.substr(0, path.find_last_of('/') + 1);
  std::vector<std::pair<std::string, std::vector<float>>> out;
  size_t end_group = text.find("</MeshGroup>");
  size_t pos = 0;
  while ((pos = text.find("<MLMesh", pos)) != std::string::npos && pos < end_group) {
    size_t a = text.find("filename=\"", pos) + 10;
    std::string name = text.substr(a, text.find('"', a) - a);
    size_t m = text.find("<MLMatrix44>", pos) + 12;
    std::istringstream ms(text.substr(m, text.find("</MLMatrix44>", m) - m));
    std::vector<float> T(16);
    for (float& v : T) ms >> v;
    out.push_back({name[0] == '/' ? name : dir + name, T});
    pos = m;
  }
  return out;
}

static inline Key Cell(const P3& p, float inv, float s) {
  return Key(static_cast<int>(std::floor(p.x * inv + s)), static_cast<int>(std::floor(p.y * inv + s)),
             static_cast<int>(std::floor(p.z * inv + s)));
}

struct Cloud {
  const std::vector<P3>* pts;
  size_t kdtree_get_point_count() const { return pts->size(); }
  float kdtree_get_pt(size_t i, size_t d) const {
    const P3& p = (*pts)[i];
    return d == 0 ? p.x : d == 1 ? p.y : p.z;
  }
  template <class BBOX>
  bool kdtree_get_bbox(BBOX&) const {
    return false;
  }
};
typedef nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<float, Cloud>, Cloud, 3> Tree;

static const float kShift[2] = {0.f, 0.5f};

struct CompCell {
  size_t points = 0;
  std::vector<size_t> complete;
};

static std::vector<float> Completeness(const std::vector<P3>& gt, const std::vector<P3>& rec, float inv,
                                       const std::vector<float>& tol) {
  size_t K = tol.size();
  std::vector<float> tol2(K);
  for (size_t k = 0; k < K; ++k) tol2[k] = tol[k] * tol[k];
  if (rec.empty()) return std::vector<float>(K, 0.f);
  Cloud cloud{&rec};
  Tree tree(3, cloud, nanoflann::KDTreeSingleIndexAdaptorParams(10));
  double tb = Now();
  tree.buildIndex();
  std::cerr << "  kd-tree build " << Now() - tb << " s\n";
  std::unordered_map<Key, CompCell, TupleHash> maps[2];
  long long n = static_cast<long long>(gt.size());
#pragma omp parallel for
  for (long long i = 0; i < n; ++i) {
    CompCell* cells[2];
#pragma omp critical
    for (int g = 0; g < 2; ++g) {
      CompCell* c = &maps[g][Cell(gt[i], inv, kShift[g])];
      ++c->points;
      if (c->complete.empty()) c->complete.resize(K, 0);
      cells[g] = c;
    }
    float q[3] = {gt[i].x, gt[i].y, gt[i].z};
    unsigned int idx;
    float d2;
    tree.knnSearch(q, 1, &idx, &d2);
    if (d2 <= tol2[K - 1]) {
#pragma omp critical
      {
        for (int g = 0; g < 2; ++g) cells[g]->complete[K - 1] += 1;
        for (int k = static_cast<int>(K) - 2; k >= 0; --k) {
          if (tol2[k] < d2) break;
          for (int g = 0; g < 2; ++g) cells[g]->complete[k] += 1;
        }
      }
    }
  }
  std::vector<double> sum(K, 0.0);
  size_t count = 0;
  for (int g = 0; g < 2; ++g) {
    count += maps[g].size();
    for (const auto& kv : maps[g])
      for (size_t k = 0; k < K; ++k) sum[k] += kv.second.complete[k] / (1.0 * kv.second.points);
  }
  std::vector<float> out(K);
  for (size_t k = 0; k < K; ++k) out[k] = sum[k] / count;
  return out;
}

struct SPD {  // scan point: position, direction, spherical coordinates
  P3 p, dir;
  float radius, inclination, azimuth;
};

const int kInc = 1024, kAz = 2 * kInc;
const float kExtAz = 2 * M_PI / kAz, kExtInc = M_PI / kInc;

static inline int Mod(int k, int n) { return ((k %= n) < 0) ? k + n : k; }

static inline void CellCoords(float az, float inc, int* ia, int* ii) {
  float fa = az / kExtAz;
  *ia = static_cast<int>(fa) + ((fa < 0.f) ? -1 : 0);
  int fi = inc / kExtInc;
  *ii = static_cast<int>(fi) + ((fi < 0.f) ? -1 : 0);
  *ii = std::max(0, std::min(kInc - 1, *ii));
}

static inline float Dot(const P3& a, const P3& b) { return a.x * b.x + (a.y * b.y + a.z * b.z); }

struct AccCell {
  size_t accurate = 0, inaccurate = 0;
};

static std::vector<float> Accuracy(const std::vector<P3>& rec, const std::vector<std::vector<P3>>& scans,
                                   const std::vector<std::vector<float>>& Ts, float inv,
                                   const std::vector<float>& tol, float r0, float tan_div) {
  size_t K = tol.size(), S = scans.size();
  std::vector<float> tol2(K);
  for (size_t k = 0; k < K; ++k) tol2[k] = tol[k] * tol[k];
  std::vector<std::vector<float>> Rt(S, std::vector<float>(9)), Tt(S, std::vector<float>(3));
  for (size_t s = 0; s < S; ++s) {
    const std::vector<float>& T = Ts[s];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) Rt[s][3 * r + c] = T[4 * c + r];
    for (int r = 0; r < 3; ++r)
      Tt[s][r] = Rt[s][3 * r] * -T[3] + (Rt[s][3 * r + 1] * -T[7] + Rt[s][3 * r + 2] * -T[11]);
  }
  std::vector<std::vector<SPD>> sph(S);
  std::vector<std::vector<std::vector<const SPD*>>> grids(S);
  for (size_t s = 0; s < S; ++s) {
    sph[s].resize(scans[s].size());
    grids[s].resize(kAz * kInc);
    for (size_t i = 0; i < scans[s].size(); ++i) {
      SPD& q = sph[s][i];
      q.p = scans[s][i];
      q.radius = std::sqrt(Dot(q.p, q.p));
      q.azimuth = atan2(q.p.y, q.p.x);
      q.inclination = acos(q.p.z / q.radius);
      q.dir = q.radius > 0 ? P3{q.p.x / q.radius, q.p.y / q.radius, q.p.z / q.radius} : q.p;
      int ia, ii;
      CellCoords(q.azimuth, q.inclination, &ia, &ii);
      grids[s][Mod(ia, kAz) + kAz * ii].push_back(&q);
    }
  }
  std::unordered_map<Key, std::vector<AccCell>, TupleHash> maps[2];
  for (size_t i = 0; i < rec.size(); ++i) {
    std::vector<AccCell>* cv[2];
    for (int g = 0; g < 2; ++g) {
      cv[g] = &maps[g][Cell(rec[i], inv, kShift[g])];
      if (cv[g]->empty()) cv[g]->resize(K);
    }
    int first = static_cast<int>(K);
    bool inaccurate = false;
    for (size_t s = 0; s < S && first > 0; ++s) {
      const float* R = Rt[s].data();
      P3 p{R[0] * rec[i].x + (R[1] * rec[i].y + R[2] * rec[i].z) + Tt[s][0],
           R[3] * rec[i].x + (R[4] * rec[i].y + R[5] * rec[i].z) + Tt[s][1],
           R[6] * rec[i].x + (R[7] * rec[i].y + R[8] * rec[i].z) + Tt[s][2]};
      float radius = std::sqrt(Dot(p, p));
      float az = atan2(p.y, p.x), inc = acos(p.z / radius);
      float rh = sqrtf(p.x * p.x + p.y * p.y);
      float beam = r0 + radius * tan_div, beam2 = beam * beam;
      float vert, horiz;
      if (beam >= radius) {
        vert = horiz = M_PI;
      } else {
        vert = asin(beam / radius);
        horiz = beam >= rh ? M_PI : asin(beam / rh);
      }
      int a0, c0, a1, c1;
      CellCoords(az - horiz, inc - vert, &a0, &c0);
      CellCoords(az + horiz, inc + vert, &a1, &c1);
      int first_s = static_cast<int>(K);
      bool inacc_s = false;
      for (int ci = c0; ci <= c1 && first_s > 0; ++ci)
        for (int ai = a0; ai <= a1 && first_s > 0; ++ai) {
          const std::vector<const SPD*>& cell = grids[s][Mod(ai, kAz) + kAz * ci];
          for (size_t t = 0; t < cell.size(); ++t) {
            const SPD* q = cell[t];
            float along = Dot(q->dir, p);
            if (along < 0) continue;
            P3 e{p.x - along * q->dir.x, p.y - along * q->dir.y, p.z - along * q->dir.z};
            if (Dot(e, e) <= beam2) {
              P3 g{q->p.x - p.x, q->p.y - p.y, q->p.z - p.z};
              float d2 = Dot(g, g);
              for (int k = 0; k < static_cast<int>(K) && k < first_s; ++k)
                if (d2 <= tol2[k]) {
                  first_s = k;
                  break;
                }
              if (first_s == 0) break;
              if (along < q->radius) inacc_s = true;
            }
          }
        }
      inaccurate |= inacc_s;
      first = std::min(first, first_s);
    }
    for (int k = first; k < static_cast<int>(K); ++k)
      for (int g = 0; g < 2; ++g) ++(*cv[g])[k].accurate;
    if (inaccurate)
      for (int k = first - 1; k >= 0; --k)
        for (int g = 0; g < 2; ++g) ++(*cv[g])[k].inaccurate;
  }
  std::vector<double> sum(K, 0.0);
  std::vector<size_t> valid(K, 0);
  for (int g = 0; g < 2; ++g)
    for (const auto& kv : maps[g])
      for (size_t k = 0; k < K; ++k) {
        size_t v = kv.second[k].accurate + kv.second[k].inaccurate;
        if (v > 0) {
          sum[k] += kv.second[k].accurate / (1.0f * v);
          ++valid[k];
        }
      }
  std::vector<float> out(K);
  for (size_t k = 0; k < K; ++k) out[k] = valid[k] ? sum[k] / valid[k] : 0.f;
  return out;
}

int main(int argc, char** argv) {
  if (argc < 4) {
    std::cerr << "usage: ref_eth3d REC.ply scan_alignment.mlp tol1,tol2,...\n";
    return 1;
  }
  std::vector<float> tol;
  std::stringstream ts(argv[3]);
  for (std::string t; std::getline(ts, t, ',');) tol.push_back(std::stof(t));
  std::sort(tol.begin(), tol.end());
  const float voxel = 0.01f, r0 = 0.001125f;
  const float inv = 1.0 / voxel;
  const float tan_div = tan(static_cast<float>(M_PI / 180.0) * 0.011f);
  double t0 = Now();
  std::cout << "Loading reconstruction: " << argv[1] << "\n";
  std::vector<P3> rec = ReadPly(argv[1]);
  std::vector<std::vector<P3>> scans;
  std::vector<std::vector<float>> Ts;
  for (const auto& m : ReadMlp(argv[2])) {
    std::cout << "Loading scan: " << m.first << "\n";
    scans.push_back(ReadPly(m.first));
    Ts.push_back(m.second);
  }
  std::vector<P3> gt;  // scans in the global frame, PCL's float order x*c0 + (y*c1 + (z*c2 + c3))
  for (size_t s = 0; s < scans.size(); ++s) {
    const std::vector<float>& T = Ts[s];
    for (const P3& q : scans[s])
      gt.push_back({q.x * T[0] + (q.y * T[1] + (q.z * T[2] + T[3])), q.x * T[4] + (q.y * T[5] + (q.z * T[6] + T[7])),
                    q.x * T[8] + (q.y * T[9] + (q.z * T[10] + T[11]))});
  }
  double t1 = Now();
  std::cout << "Computing completeness\n";
  std::vector<float> comp = Completeness(gt, rec, inv, tol);
  double t2 = Now();
  std::cout << "Computing accuracy\n";
  std::vector<float> acc = Accuracy(rec, scans, Ts, inv, tol, r0, tan_div);
  double t3 = Now();
  std::cerr << "step wall seconds: loading " << t1 - t0 << ", completeness " << t2 - t1 << ", accuracy " << t3 - t2
            << "\n";
  std::cout << "Tolerances:";
  for (float t : tol) std::cout << " " << t;
  std::cout << "\nCompletenesses:";
  for (float c : comp) std::cout << " " << c;
  std::cout << "\nAccuracies:";
  for (float a : acc) std::cout << " " << a;
  std::cout << "\nF1-scores:";
  for (size_t k = 0; k < tol.size(); ++k)
    std::cout << " " << ((acc[k] <= 0 && comp[k] <= 0) ? 0.f : 2 * acc[k] * comp[k] / (acc[k] + comp[k]));
  std::cout << "\n";
  return 0;
}
