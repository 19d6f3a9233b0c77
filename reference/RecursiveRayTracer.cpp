// RecursiveRayTracer.cpp — an independent reference renderer for rtfit's `course` integrator.
//
// A plain course-style Whitted tracer: scalar, recursive, brute-force intersection over all
// objects, double precision, OpenMP over image rows. It reads the .cfg format of rtfit's SPEC
// section 1 with its own parser and renders by SPEC section 2, one ray through each pixel
// centre. `traceRec` follows the course handout's pseudo-code for the mirror and refraction
// blocks line by line and keeps its variable names (L, N, c, g, n, eta, kr, Ir, It).
//
//   RecursiveRayTracer SCENE.cfg OUT.pfm [--fresnel schlick|exact] [--aov AOV.pfm] [--stats]
//
// OUT.pfm is a linear float PFM ("PF", little-endian, scale -1.0, rows bottom to top).
// A malformed scene prints `FILE:LINE: message` on stderr and exits with status 1; bad
// command-line arguments exit with status 2; an unwritable output exits with status 3.
//
// --aov writes per-pixel diagnostics as one PFM of width W and height 3H: three W×H planes,
// stacked top to bottom, each with three channels (see struct Aov below).
// --stats prints one line to stdout: `render_seconds S rays R shadow_rays T threads N`
// (the time of the render loop alone, without parsing or writing).
//
// Build: g++ -O2 -std=c++17 -fopenmp reference/*.cpp -o RecursiveRayTracer
//
// Built with -DRTFIT_MISTAKES (a test-only build, reference/bin/RecursiveRayTracer-mistakes),
// the program also accepts `--mistake ID`, repeatable: each switches on one common mistake of
// a student's traceRec (the ids of rtfit/integrator/mistakes.py), implemented here on its
// own. Without the define, mistake(ID) is a constant false and the program is the plain one.

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <limits>
#include <map>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

#ifdef RTFIT_MISTAKES
#include <set>
#endif

typedef double Real;

// ---------------------------------------------------------------------------------------------
// Mistakes (the -DRTFIT_MISTAKES build only)
// ---------------------------------------------------------------------------------------------

#ifdef RTFIT_MISTAKES
static const char *const MistakeIds[] = {
    "eta-not-inverted",     // eta not inverted when the ray leaves the glass
    "normal-not-flipped",   // N not flipped for rays inside the glass
    "no-tir",               // no total-internal-reflection branch: g = sqrt(g2 < 0) is NaN
    "fresnel-swapped",      // (1 - kr)·Ir + kr·It
    "no-one-minus-f",       // kr·Ir + It
    "schlick-wrong-cosine", // Schlick with the transmitted cosine g/n
    "schlick-wrong-r0",     // r0 = (n - 1)/(n + 1), not squared
    "mirror-sign",          // mirror direction normalize(L + 2(L·N)N)
    "depth-off-by-one",     // recursion one level deeper than max_depth
    "glass-no-shadow",      // shadow rays pass through glass
    "shadow-transmits",     // shadow rays attenuated by glass (1 - F) and mirrors (kr)
    "ray-offset-missing",   // secondary rays start at the hit itself (acne)
    "ambient-per-light",    // ka·Ia added in every light's term
    "falloff-distance",     // inverse_square lights divided by dist, not dist²
    "camera-handedness",    // right = normalize(up × f): the image mirrored
    "fov-axis",             // fovy spans the width
};
static std::set<std::string> mistakes_on;
static bool mistake(const char *id) { return mistakes_on.count(id) != 0; }
#else
static constexpr bool mistake(const char *) { return false; }
#endif

// ---------------------------------------------------------------------------------------------
// Vectors
// ---------------------------------------------------------------------------------------------

struct vec3 {
    Real x = 0, y = 0, z = 0;
    vec3() = default;
    vec3(Real x_, Real y_, Real z_) : x(x_), y(y_), z(z_) {}
    vec3 operator+(const vec3 &b) const { return {x + b.x, y + b.y, z + b.z}; }
    vec3 operator-(const vec3 &b) const { return {x - b.x, y - b.y, z - b.z}; }
    vec3 operator-() const { return {-x, -y, -z}; }
    vec3 operator*(Real s) const { return {x * s, y * s, z * s}; }
    vec3 operator/(Real s) const { return {x / s, y / s, z / s}; }
    vec3 &operator+=(const vec3 &b) { x += b.x; y += b.y; z += b.z; return *this; }
    Real operator[](int i) const { return i == 0 ? x : (i == 1 ? y : z); }
};
static inline vec3 operator*(Real s, const vec3 &v) { return v * s; }
static inline vec3 mul(const vec3 &a, const vec3 &b) { return {a.x * b.x, a.y * b.y, a.z * b.z}; }
static inline Real dot(const vec3 &a, const vec3 &b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
static inline vec3 cross(const vec3 &a, const vec3 &b) {
    return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
static inline Real length(const vec3 &a) { return std::sqrt(dot(a, a)); }
static inline vec3 normalize(const vec3 &a) { return a / length(a); }

// ---------------------------------------------------------------------------------------------
// Scene
// ---------------------------------------------------------------------------------------------

struct Material {
    enum Type { Diffuse_Type, Blinn_Phong_Type, Perfect_Specular_Type, Specular_Refraction_Type,
                Emissive_Type };
    Type type = Diffuse_Type;
    std::string name;
    int line = 0;
    vec3 kd, ks, ka, kr, radiance;
    bool has_ka = false;
    Real shininess = 1;
    Real eta = 1;
    bool checker = false;   // kd2 / radiance2 with check_size
    vec3 color2;            // kd2 or radiance2
    Real check_size = 1;
};

struct Object {
    enum Kind { Sphere, Plane, Quad, Triangle };
    Kind kind = Sphere;
    vec3 a, b, c;   // sphere: centre; plane: point, unit normal; quad: corner, edge1, edge2;
                    // triangle: v0, v1, v2
    Real radius = 1;
    vec3 N;         // front normal (plane, quad, triangle)
    std::string material_name;
    std::string name;   // the name statement's, or the default sphere0, quad1, ...
    int line = 0;
    int material = -1;
};

struct Light {
    bool directional = false;
    vec3 position;      // point light
    vec3 direction;     // directional light: unit direction the light travels
    vec3 intensity;
    bool inverse_square = false;
    std::string name;   // the name statement's, or the default light0, light1, ...
};

struct Scene {
    int width = 0, height = 0;
    vec3 eye, lookat, up;
    Real fovy = 0;
    vec3 background, ambient;
    int max_depth = 5;
    std::vector<Light> lights;
    std::vector<Material> materials;
    std::vector<Object> objects;
};

// ---------------------------------------------------------------------------------------------
// The .cfg parser (SPEC section 1)
// ---------------------------------------------------------------------------------------------

struct ParseError {
    int line;
    std::string message;
};

struct Token {
    std::string text;
    int column;
};

// Attribute value kinds.
enum Kind { K_RGB, K_VEC3, K_POS, K_NUM, K_NAME, K_WORD };

struct AttrSpec {
    const char *key;
    Kind kind;
};

class Parser {
public:
    Parser(const std::string &filename, const std::string &text) : filename_(filename), text_(text) {}
    Scene parse();

private:
    [[noreturn]] void fail(const std::string &message) const { throw ParseError{line_, message}; }

    static bool isNumber(const std::string &s);
    Real number(const Token &t);
    long long integer(const Token &t);
    std::map<std::string, std::vector<Token>> attributes(const std::vector<Token> &toks,
                                                         size_t start,
                                                         const std::vector<AttrSpec> &spec);
    vec3 vec(const std::vector<Token> &v);
    void require(const std::map<std::string, std::vector<Token>> &a,
                 std::initializer_list<const char *> keys, const char *what);

    void camera(const std::vector<Token> &toks);
    void light(const std::vector<Token> &toks);
    void material(const std::vector<Token> &toks);
    void object(const std::vector<Token> &toks);
    // The statement's name (or the default PREFIXn), claimed in the shared namespace.
    std::string named(std::map<std::string, std::vector<Token>> &a, const std::string &prefix);
    void claim(const std::string &name);

    std::string filename_;
    std::string text_;
    int line_ = 0;
    Scene scene_;
    std::map<std::string, int> header_seen_;
    std::map<std::string, int> kind_count_;  // default names count per kind
    std::map<std::string, int> names_;       // name -> line first used
};

static bool validName(const std::string &s) {
    if (s.empty()) return false;
    auto first = [](char ch) { return std::isalpha((unsigned char)ch) || ch == '_'; };
    if (!first(s[0])) return false;
    for (char ch : s)
        if (!(std::isalnum((unsigned char)ch) || ch == '_' || ch == '-')) return false;
    return true;
}

// The first byte offset at which `s` is not valid UTF-8, or npos.
static size_t firstInvalidUtf8(const std::string &s) {
    size_t i = 0, n = s.size();
    while (i < n) {
        unsigned char c = (unsigned char)s[i];
        if (c < 0x80) { i++; continue; }
        int len;
        uint32_t cp;
        if (c >= 0xC2 && c <= 0xDF) { len = 2; cp = c & 0x1F; }
        else if (c >= 0xE0 && c <= 0xEF) { len = 3; cp = c & 0x0F; }
        else if (c >= 0xF0 && c <= 0xF4) { len = 4; cp = c & 0x07; }
        else return i;
        if (i + len > n) return i;
        for (int k = 1; k < len; k++) {
            unsigned char cc = (unsigned char)s[i + k];
            if ((cc & 0xC0) != 0x80) return i;
            cp = (cp << 6) | (cc & 0x3F);
        }
        if ((len == 3 && cp < 0x800) || (len == 4 && (cp < 0x10000 || cp > 0x10FFFF)) ||
            (cp >= 0xD800 && cp <= 0xDFFF))
            return i;
        i += len;
    }
    return std::string::npos;
}

// Decimal numbers only: optional sign, digits with an optional fraction, optional exponent.
bool Parser::isNumber(const std::string &s) {
    size_t i = 0, n = s.size();
    if (i < n && (s[i] == '+' || s[i] == '-')) i++;
    size_t digits = 0;
    while (i < n && std::isdigit((unsigned char)s[i])) { i++; digits++; }
    if (i < n && s[i] == '.') {
        i++;
        while (i < n && std::isdigit((unsigned char)s[i])) { i++; digits++; }
    }
    if (digits == 0) return false;
    if (i < n && (s[i] == 'e' || s[i] == 'E')) {
        i++;
        if (i < n && (s[i] == '+' || s[i] == '-')) i++;
        size_t ed = 0;
        while (i < n && std::isdigit((unsigned char)s[i])) { i++; ed++; }
        if (ed == 0) return false;
    }
    return i == n;
}

Real Parser::number(const Token &t) {
    if (!isNumber(t.text)) fail("'" + t.text + "' is not a number");
    Real v = std::strtod(t.text.c_str(), nullptr);
    if (!std::isfinite(v)) fail("'" + t.text + "' is not a finite number");
    return v;
}

// Integers are written without a fraction or exponent: [+-]?[0-9]+.
long long Parser::integer(const Token &t) {
    Real v = number(t);
    const std::string &s = t.text;
    size_t i = (s[0] == '+' || s[0] == '-') ? 1 : 0;
    if (i == s.size() || s.find_first_not_of("0123456789", i) != std::string::npos)
        fail("'" + s + "' is not an integer");
    return std::fabs(v) > 1e15 ? (v < 0 ? -1000000000000000LL : 1000000000000000LL)
                               : (long long)v;
}

static int valueCount(Kind k) { return (k == K_RGB || k == K_VEC3) ? 3 : 1; }

// Parse `key value…` pairs from toks[start:] against `spec`.
std::map<std::string, std::vector<Token>> Parser::attributes(const std::vector<Token> &toks,
                                                             size_t start,
                                                             const std::vector<AttrSpec> &spec) {
    std::map<std::string, std::vector<Token>> out;
    size_t i = start;
    while (i < toks.size()) {
        const Token &key = toks[i];
        const AttrSpec *found = nullptr;
        for (const AttrSpec &s : spec)
            if (key.text == s.key) found = &s;
        if (!found) {
            if (isNumber(key.text) && i > start) fail("too many values before '" + key.text + "'");
            fail("unknown attribute '" + key.text + "'");
        }
        if (out.count(key.text)) fail("repeated attribute '" + key.text + "'");
        int n = valueCount(found->kind);
        std::vector<Token> vals;
        for (int k = 0; k < n; k++) {
            size_t j = i + 1 + k;
            if (j >= toks.size())
                fail("'" + key.text + "' needs " + std::to_string(n) + " value(s)");
            if (found->kind != K_NAME && found->kind != K_WORD && !isNumber(toks[j].text)) {
                bool is_key = false;
                for (const AttrSpec &s : spec)
                    if (toks[j].text == s.key) is_key = true;
                if (is_key) fail("'" + key.text + "' needs " + std::to_string(n) + " value(s)");
            }
            vals.push_back(toks[j]);
        }
        // Validate the values now, so that errors name this line.
        for (const Token &v : vals) {
            switch (found->kind) {
            case K_RGB: {
                Real x = number(v);
                if (x < 0) fail("'" + key.text + "' values must be >= 0, got " + v.text);
                break;
            }
            case K_VEC3:
            case K_NUM: number(v); break;
            case K_POS: {
                Real x = number(v);
                if (!(x > 0)) fail("'" + key.text + "' must be > 0, got " + v.text);
                break;
            }
            case K_NAME:
                if (!validName(v.text)) fail("'" + v.text + "' is not a valid name");
                break;
            case K_WORD: break;
            }
        }
        out[key.text] = vals;
        i += 1 + n;
    }
    return out;
}

vec3 Parser::vec(const std::vector<Token> &v) {
    return {number(v[0]), number(v[1]), number(v[2])};
}

void Parser::require(const std::map<std::string, std::vector<Token>> &a,
                     std::initializer_list<const char *> keys, const char *what) {
    for (const char *k : keys)
        if (!a.count(k)) fail(std::string(what) + " needs '" + k + "'");
}

// `a` scaled to unit length without overflow; the zero vector stays zero.
static vec3 unit(const vec3 &a) {
    Real m = std::max({std::fabs(a.x), std::fabs(a.y), std::fabs(a.z)});
    if (m == 0) return a;
    return normalize(a / m);
}
static bool isZero(const vec3 &a) { return a.x == 0 && a.y == 0 && a.z == 0; }
static bool isFinite(const vec3 &a) {
    return std::isfinite(a.x) && std::isfinite(a.y) && std::isfinite(a.z);
}

// Two directions count as parallel when the sine of their angle is below 1e-7 (about single
// precision), or when one of them is zero.
static bool parallel(const vec3 &a, const vec3 &b) {
    if (isZero(a) || isZero(b)) return true;
    return length(cross(unit(a), unit(b))) < 1e-7;
}

void Parser::camera(const std::vector<Token> &toks) {
    auto a = attributes(toks, 1, {{"eye", K_VEC3}, {"lookat", K_VEC3}, {"up", K_VEC3},
                                  {"fovy", K_NUM}});
    require(a, {"eye", "lookat", "up", "fovy"}, "camera");
    scene_.eye = vec(a["eye"]);
    scene_.lookat = vec(a["lookat"]);
    scene_.up = vec(a["up"]);
    scene_.fovy = number(a["fovy"][0]);
    if (!(scene_.fovy > 0 && scene_.fovy < 180)) fail("fovy must be in (0, 180)");
    vec3 f = scene_.lookat - scene_.eye;
    if (isZero(f)) fail("camera eye and lookat coincide");
    if (!isFinite(f)) fail("camera lookat - eye overflows");
    if (parallel(f, scene_.up)) fail("camera up is parallel to the view direction (or zero)");
}

void Parser::light(const std::vector<Token> &toks) {
    if (toks.size() < 2) fail("light needs a type: point or directional");
    Light l;
    if (toks[1].text == "point") {
        auto a = attributes(toks, 2, {{"position", K_VEC3}, {"intensity", K_RGB},
                                      {"falloff", K_WORD}, {"name", K_NAME}});
        l.name = named(a, "light");
        require(a, {"position", "intensity"}, "point light");
        l.position = vec(a["position"]);
        l.intensity = vec(a["intensity"]);
        if (a.count("falloff")) {
            const std::string &f = a["falloff"][0].text;
            if (f == "inverse_square") l.inverse_square = true;
            else if (f != "none") fail("falloff must be none or inverse_square, got '" + f + "'");
        }
    } else if (toks[1].text == "directional") {
        auto a = attributes(toks, 2, {{"direction", K_VEC3}, {"intensity", K_RGB},
                                      {"name", K_NAME}});
        l.name = named(a, "light");
        require(a, {"direction", "intensity"}, "directional light");
        l.directional = true;
        vec3 d = vec(a["direction"]);
        if (isZero(d)) fail("light direction is zero");
        l.direction = unit(d);
        l.intensity = vec(a["intensity"]);
    } else {
        fail("unknown light type '" + toks[1].text + "'");
    }
    scene_.lights.push_back(l);
}

void Parser::claim(const std::string &name) {
    if (name == "camera" || name == "background" || name == "ambient" || name == "integrator")
        fail("the name '" + name + "' is reserved");
    if (names_.count(name))
        fail("duplicate name '" + name + "' (first used at line " +
             std::to_string(names_[name]) + ")");
    names_[name] = line_;
}

std::string Parser::named(std::map<std::string, std::vector<Token>> &a,
                          const std::string &prefix) {
    std::string name = prefix + std::to_string(kind_count_[prefix]++);
    if (a.count("name")) {
        name = a["name"][0].text;
        if (!validName(name)) fail("'" + name + "' is not a valid name");
    }
    claim(name);
    return name;
}

void Parser::material(const std::vector<Token> &toks) {
    if (toks.size() < 2) fail("material needs a name and a type");
    Material m;
    m.name = toks[1].text;
    m.line = line_;
    if (!validName(m.name)) fail("'" + m.name + "' is not a valid material name");

    for (const Material &other : scene_.materials)
        if (other.name == m.name) fail("duplicate material name '" + m.name + "'");
    claim(m.name);
    if (toks.size() < 3) fail("material needs a type");
    const std::string &type = toks[2].text;
    auto checker = [&](std::map<std::string, std::vector<Token>> &a, const char *key2) {
        bool has2 = a.count(key2), hass = a.count("check_size");
        if (has2 != hass) fail(std::string("'") + key2 + "' and 'check_size' go together");
        if (has2) {
            m.checker = true;
            m.color2 = vec(a[key2]);
            m.check_size = number(a["check_size"][0]);
        }
    };
    if (type == "diffuse" || type == "blinn_phong") {
        bool phong = type == "blinn_phong";
        std::vector<AttrSpec> spec = {{"kd", K_RGB}, {"ka", K_RGB}, {"kd2", K_RGB},
                                      {"check_size", K_POS}};
        if (phong) {
            spec.push_back({"ks", K_RGB});
            spec.push_back({"shininess", K_POS});
        }
        auto a = attributes(toks, 3, spec);
        if (phong) require(a, {"kd", "ks", "shininess"}, "blinn_phong material");
        else require(a, {"kd"}, "diffuse material");
        m.type = phong ? Material::Blinn_Phong_Type : Material::Diffuse_Type;
        m.kd = vec(a["kd"]);
        if (a.count("ka")) { m.has_ka = true; m.ka = vec(a["ka"]); }
        if (phong) {
            m.ks = vec(a["ks"]);
            m.shininess = number(a["shininess"][0]);
        }
        checker(a, "kd2");
    } else if (type == "perfect_specular") {
        auto a = attributes(toks, 3, {{"kr", K_RGB}});
        require(a, {"kr"}, "perfect_specular material");
        m.type = Material::Perfect_Specular_Type;
        m.kr = vec(a["kr"]);
    } else if (type == "specular_refraction") {
        auto a = attributes(toks, 3, {{"eta", K_POS}});
        require(a, {"eta"}, "specular_refraction material");
        m.type = Material::Specular_Refraction_Type;
        m.eta = number(a["eta"][0]);
    } else if (type == "emissive") {
        auto a = attributes(toks, 3, {{"radiance", K_RGB}, {"radiance2", K_RGB},
                                      {"check_size", K_POS}});
        require(a, {"radiance"}, "emissive material");
        m.type = Material::Emissive_Type;
        m.radiance = vec(a["radiance"]);
        checker(a, "radiance2");
    } else {
        fail("unknown material type '" + type + "'");
    }
    scene_.materials.push_back(m);
}

void Parser::object(const std::vector<Token> &toks) {
    Object o;
    o.line = line_;
    const std::string &kw = toks[0].text;
    if (kw == "sphere") {
        auto a = attributes(toks, 1, {{"center", K_VEC3}, {"radius", K_POS},
                                      {"material", K_NAME}, {"name", K_NAME}});
        o.name = named(a, "sphere");
        require(a, {"center", "radius", "material"}, "sphere");
        o.kind = Object::Sphere;
        o.a = vec(a["center"]);
        o.radius = number(a["radius"][0]);
        o.material_name = a["material"][0].text;
    } else if (kw == "plane") {
        auto a = attributes(toks, 1, {{"point", K_VEC3}, {"normal", K_VEC3},
                                      {"material", K_NAME}, {"name", K_NAME}});
        o.name = named(a, "plane");
        require(a, {"point", "normal", "material"}, "plane");
        o.kind = Object::Plane;
        o.a = vec(a["point"]);
        vec3 n = vec(a["normal"]);
        if (isZero(n)) fail("plane normal is zero");
        o.N = o.b = unit(n);
        o.material_name = a["material"][0].text;
    } else if (kw == "quad") {
        auto a = attributes(toks, 1, {{"corner", K_VEC3}, {"edge1", K_VEC3}, {"edge2", K_VEC3},
                                      {"material", K_NAME}, {"name", K_NAME}});
        o.name = named(a, "quad");
        require(a, {"corner", "edge1", "edge2", "material"}, "quad");
        o.kind = Object::Quad;
        o.a = vec(a["corner"]);
        o.b = vec(a["edge1"]);
        o.c = vec(a["edge2"]);
        if (isZero(o.b) || isZero(o.c)) fail("quad edge is zero");
        if (parallel(o.b, o.c)) fail("quad edges are parallel (zero area)");
        o.N = unit(cross(unit(o.b), unit(o.c)));
        o.material_name = a["material"][0].text;
    } else {  // triangle
        auto a = attributes(toks, 1, {{"v0", K_VEC3}, {"v1", K_VEC3}, {"v2", K_VEC3},
                                      {"material", K_NAME}, {"name", K_NAME}});
        o.name = named(a, "triangle");
        require(a, {"v0", "v1", "v2", "material"}, "triangle");
        o.kind = Object::Triangle;
        o.a = vec(a["v0"]);
        o.b = vec(a["v1"]);
        o.c = vec(a["v2"]);
        const vec3 e1 = o.b - o.a, e2 = o.c - o.a;
        if (!isFinite(e1) || !isFinite(e2)) fail("triangle edges overflow");
        if (isZero(o.c - o.b) || parallel(e1, e2)) fail("triangle has zero area");
        o.N = unit(cross(unit(e1), unit(e2)));
        o.material_name = a["material"][0].text;
    }
    scene_.objects.push_back(o);
}

Scene Parser::parse() {
    size_t bad = firstInvalidUtf8(text_);
    if (bad != std::string::npos) {
        line_ = 1 + (int)std::count(text_.begin(), text_.begin() + bad, '\n');
        fail("text is not valid UTF-8");
    }
    // A UTF-8 byte-order mark at the start is ignored.
    if (text_.compare(0, 3, "\xEF\xBB\xBF") == 0) text_.erase(0, 3);
    std::istringstream in(text_);
    std::string raw;
    int lines = 0;
    while (std::getline(in, raw)) {
        line_ = ++lines;
        if (!raw.empty() && raw.back() == '\r') raw.pop_back();
        size_t hash = raw.find('#');
        if (hash != std::string::npos) raw.resize(hash);
        std::vector<Token> toks;
        for (size_t i = 0; i < raw.size();) {
            if (raw[i] == ' ' || raw[i] == '\t') { i++; continue; }
            size_t j = i;
            while (j < raw.size() && raw[j] != ' ' && raw[j] != '\t') j++;
            toks.push_back({raw.substr(i, j - i), (int)i + 1});
            i = j;
        }
        if (toks.empty()) continue;
        const std::string &kw = toks[0].text;
        bool header = kw == "image" || kw == "camera" || kw == "background" || kw == "ambient" ||
                      kw == "max_depth";
        if (header) {
            if (header_seen_.count(kw))
                fail("repeated '" + kw + "' (first on line " + std::to_string(header_seen_[kw]) +
                     ")");
            header_seen_[kw] = line_;
        }
        auto exactly = [&](size_t n) {
            if (toks.size() != n + 1)
                fail("'" + kw + "' needs " + std::to_string(n) + " value(s), got " +
                     std::to_string(toks.size() - 1));
        };
        if (kw == "image") {
            exactly(2);
            long long w = integer(toks[1]), h = integer(toks[2]);
            if (w < 1 || w > 16384 || h < 1 || h > 16384)
                fail("image size must be integers in 1..16384");
            scene_.width = (int)w;
            scene_.height = (int)h;
        } else if (kw == "camera") {
            camera(toks);
        } else if (kw == "background" || kw == "ambient") {
            exactly(3);
            vec3 v(number(toks[1]), number(toks[2]), number(toks[3]));
            if (v.x < 0 || v.y < 0 || v.z < 0) fail("'" + kw + "' values must be >= 0");
            (kw == "background" ? scene_.background : scene_.ambient) = v;
        } else if (kw == "max_depth") {
            exactly(1);
            long long d = integer(toks[1]);
            if (d < 0 || d > 64) fail("max_depth must be an integer in 0..64");
            scene_.max_depth = (int)d;
        } else if (kw == "light") {
            light(toks);
        } else if (kw == "material") {
            material(toks);
        } else if (kw == "sphere" || kw == "plane" || kw == "quad" || kw == "triangle") {
            object(toks);
        } else {
            fail("unknown statement '" + kw + "'");
        }
    }
    // Materials may be defined after the objects that use them: resolve names at the end.
    for (Object &o : scene_.objects) {
        line_ = o.line;
        for (size_t k = 0; k < scene_.materials.size(); k++)
            if (scene_.materials[k].name == o.material_name) o.material = (int)k;
        if (o.material < 0) fail("undefined material '" + o.material_name + "'");
        const Material &m = scene_.materials[o.material];
        if (m.checker && (o.kind == Object::Sphere || o.kind == Object::Triangle))
            fail("checker material '" + m.name + "' is allowed on planes and quads only");
    }
    // Statements with no offending token are reported on the line after the last one.
    line_ = lines + 1;
    if (!header_seen_.count("image")) fail("missing required 'image' statement");
    if (!header_seen_.count("camera")) fail("missing required 'camera' statement");
    return scene_;
}

// ---------------------------------------------------------------------------------------------
// Rays, intersection and the spawn-ray offset
// ---------------------------------------------------------------------------------------------

struct Ray {
    vec3 o, d;      // origin and unit direction
    Real tmax;
    Ray(const vec3 &o_, const vec3 &d_, Real tmax_ = std::numeric_limits<Real>::infinity())
        : o(o_), d(d_), tmax(tmax_) {}
    vec3 getPosition(Real t) const { return o + t * d; }
    const vec3 &getUnitDir() const { return d; }
};

struct HitRecord {
    Real t;
    int object;
    vec3 normal;    // geometric front normal N (outward on spheres)
    Real u = 0, v = 0;  // quad: (s, t) in [0,1]²
};

// The secondary-ray offset (SPEC 2.5), the same rule as rtfit's `course` integrator
// (rtfit/integrator.py: RAY_EPSILON, SHADOW_EPSILON):
//
//   o' = p + sign(N·d) · RayEpsilon · s · N,   s = max(|p_x|, |p_y|, |p_z|, r)
//
// i.e. the origin moves along the geometric normal N, towards the side the new ray
// travels, by a fraction RayEpsilon = 2^-16 of the hit's scale s: its largest coordinate
// magnitude, or the sphere's radius r if that is larger (r = 0 on flat shapes). The
// offset is relative, so a uniformly scaled scene renders like the original; 2^-16 is
// 256 float32 rounding steps of s, which is what the float32 kernel needs to stay off the
// surface it leaves. A shadow ray to a point light ends SHADOW_EPSILON = 2^-13 of its
// length short of the light; a shadow ray against a directional light is unbounded.
// A ray parallel to the surface (N·d = 0) moves to the front side.
static const Real RayEpsilon = 1.0 / 65536.0;     // 2^-16
static const Real ShadowEpsilon = 1.0 / 8192.0;   // 2^-13

static vec3 offset_p(const vec3 &p, const vec3 &N, const vec3 &d, Real radius) {
    if (mistake("ray-offset-missing")) return p;
    Real scale = std::max({std::fabs(p.x), std::fabs(p.y), std::fabs(p.z), radius});
    Real mag = scale * RayEpsilon;
    if (dot(N, d) < 0) mag = -mag;
    return p + mag * N;
}
static Ray spawn_ray(const vec3 &p, const vec3 &N, const vec3 &d, Real radius) {
    return Ray(offset_p(p, N, d, radius), d);
}
static Ray spawn_ray_to(const vec3 &p, const vec3 &N, const vec3 &target, Real radius) {
    vec3 o = offset_p(p, N, target - p, radius);
    vec3 d = target - o;
    Real dist = length(d);
    return Ray(o, d / dist, dist * (1 - ShadowEpsilon));
}

static bool intersectObject(const Object &obj, const Ray &ray, Real tmax, HitRecord &rec) {
    const vec3 &o = ray.o, &d = ray.d;
    switch (obj.kind) {
    case Object::Sphere: {
        vec3 oc = o - obj.a;
        Real b = dot(oc, d);
        Real cc = dot(oc, oc) - obj.radius * obj.radius;
        Real disc = b * b - cc;
        if (disc < 0) return false;
        Real sq = std::sqrt(disc);
        Real t = -b - sq;
        if (!(t > 0)) t = -b + sq;
        if (!(t > 0) || !(t < tmax)) return false;
        rec.t = t;
        rec.normal = normalize(ray.getPosition(t) - obj.a);
        return true;
    }
    case Object::Plane: {
        Real denom = dot(d, obj.N);
        if (denom == 0) return false;
        Real t = dot(obj.a - o, obj.N) / denom;
        if (!(t > 0) || !(t < tmax)) return false;
        rec.t = t;
        rec.normal = obj.N;
        return true;
    }
    case Object::Quad: {
        vec3 n = cross(obj.b, obj.c);
        Real denom = dot(d, n);
        if (denom == 0) return false;
        Real t = dot(obj.a - o, n) / denom;
        if (!(t > 0) || !(t < tmax)) return false;
        vec3 w = ray.getPosition(t) - obj.a;
        Real nn = dot(n, n);
        Real s = dot(cross(w, obj.c), n) / nn;   // w = s·edge1 + t·edge2
        Real tt = dot(cross(obj.b, w), n) / nn;
        if (s < 0 || s > 1 || tt < 0 || tt > 1) return false;
        rec.t = t;
        rec.normal = obj.N;
        rec.u = s;
        rec.v = tt;
        return true;
    }
    case Object::Triangle: {  // Möller–Trumbore
        vec3 e1 = obj.b - obj.a, e2 = obj.c - obj.a;
        vec3 pv = cross(d, e2);
        Real det = dot(e1, pv);
        if (det == 0) return false;
        Real inv = 1 / det;
        vec3 tv = o - obj.a;
        Real u = dot(tv, pv) * inv;
        if (u < 0 || u > 1) return false;
        vec3 qv = cross(tv, e1);
        Real v = dot(d, qv) * inv;
        if (v < 0 || u + v > 1) return false;
        Real t = dot(e2, qv) * inv;
        if (!(t > 0) || !(t < tmax)) return false;
        rec.t = t;
        rec.normal = obj.N;
        return true;
    }
    }
    return false;
}

// ---------------------------------------------------------------------------------------------
// Per-pixel diagnostics (--aov)
// ---------------------------------------------------------------------------------------------

// Plane 0 (first hit):   object index (-1 for a miss), |d·N|, distance to the nearest checker
//                        cell edge in cell units (0..0.5; 1 where the surface has no checker).
// Plane 1 (whole tree):  hash of the object indices hit along the ray tree (24 bits, exact in
//                        float32), min |d·N| over all hits, min checker-edge distance.
// Plane 2 (lighting):    hash of the shadow-ray visibilities of every shaded hit, min |Ns·L|
//                        over shaded hits and lights (1 where none), hash of checker cell
//                        parities over the tree.
struct Aov {
    Real first_id = -1, first_cos = 1, first_edge = 1;
    uint32_t hit_hash = 2166136261u, vis_hash = 2166136261u, cell_hash = 2166136261u;
    Real min_cos = 1, min_edge = 1, min_nsl = 1;
    bool first = true;
    static void mix(uint32_t &h, uint32_t x) { h = (h ^ x) * 16777619u; }
    static Real fold(uint32_t h) { return (Real)((h ^ (h >> 24)) & 0xFFFFFFu); }
};

// ---------------------------------------------------------------------------------------------
// The tracer
// ---------------------------------------------------------------------------------------------

class RecursiveRayTracer {
public:
    RecursiveRayTracer(const Scene &scene, bool exact_fresnel)
        : scene_(scene), exact_fresnel_(exact_fresnel),
          max_recursion_depth(scene.max_depth + (mistake("depth-off-by-one") ? 1 : 0)) {
        // SPEC 2 camera: forward f, right r = normalize(f × up), true up u = r × f.
        f_ = normalize(scene.lookat - scene.eye);
        r_ = normalize(cross(f_, scene.up));
        u_ = cross(r_, f_);
        tan_half_ = std::tan(scene.fovy * M_PI / 360.0);
        if (mistake("camera-handedness")) r_ = normalize(cross(scene.up, f_));
    }

    vec3 traceRec(const Ray &ray, int recursionDepth, Aov *aov = nullptr) const;
    // Rays traced (intersected) and shadow rays tested, per thread (see main).
    struct Counters { uint64_t rays = 0, shadow_rays = 0; };
    static thread_local Counters counters;
    vec3 primaryDirection(Real x, Real y) const;

private:
    bool intersect(const Ray &ray, HitRecord &record) const;
    bool occluded(const Ray &ray) const;
#ifdef RTFIT_MISTAKES
    vec3 transmitted(const Ray &ray) const;
#endif
    vec3 localIllumination(const Material &m, const HitRecord &record, const vec3 &hitPos,
                           const Ray &ray, Aov *aov) const;
    bool checkerCell(const Object &obj, const HitRecord &record, const vec3 &hitPos,
                     const Material &m, Real *edge) const;
    void noteHit(Aov &aov, const Ray &ray, const HitRecord &record, const vec3 &hitPos) const;
    // The radius of the sphere a hit lies on (0 on flat shapes), for the ray offset.
    Real hitRadius(const HitRecord &record) const {
        const Object &obj = scene_.objects[record.object];
        return obj.kind == Object::Sphere ? obj.radius : 0;
    }

    const Scene &scene_;
    bool exact_fresnel_;
    int max_recursion_depth;
    vec3 f_, r_, u_;
    Real tan_half_ = 1;
};

thread_local RecursiveRayTracer::Counters RecursiveRayTracer::counters;

bool RecursiveRayTracer::intersect(const Ray &ray, HitRecord &record) const {
    counters.rays++;
    bool hit = false;
    Real tmax = ray.tmax;
    HitRecord rec;
    for (size_t i = 0; i < scene_.objects.size(); i++) {
        if (intersectObject(scene_.objects[i], ray, tmax, rec)) {
            hit = true;
            tmax = rec.t;
            rec.object = (int)i;
            record = rec;
        }
    }
    return hit;
}

// Any surface at all (mirrors, glass and emissive ones included) blocks a shadow ray.
bool RecursiveRayTracer::occluded(const Ray &ray) const {
    counters.shadow_rays++;
    HitRecord rec;
    for (const Object &obj : scene_.objects) {
        if (mistake("glass-no-shadow") &&
            scene_.materials[obj.material].type == Material::Specular_Refraction_Type)
            continue;
        if (intersectObject(obj, ray, ray.tmax, rec)) return true;
    }
    return false;
}

#ifdef RTFIT_MISTAKES
// shadow-transmits: the product over every surface crossing of the shadow ray within
// (0, tmax) (both of a sphere's): glass lets 1 - F through, Schlick's F at the ray's
// cosine |d·N| (1 with glass-no-shadow too), a mirror its kr, anything else nothing.
vec3 RecursiveRayTracer::transmitted(const Ray &ray) const {
    counters.shadow_rays++;
    vec3 through(1, 1, 1);
    const vec3 &o = ray.o, &d = ray.d;
    for (const Object &obj : scene_.objects) {
        std::vector<std::pair<Real, vec3>> crossings;  // t and the normal there
        if (obj.kind == Object::Sphere) {
            const vec3 oc = o - obj.a;
            const Real b = dot(oc, d), disc = b * b - dot(oc, oc) + obj.radius * obj.radius;
            if (disc >= 0) {
                for (Real t : {-b - std::sqrt(disc), -b + std::sqrt(disc)})
                    if (t > 0 && t < ray.tmax)
                        crossings.push_back({t, (ray.getPosition(t) - obj.a) / obj.radius});
            }
        } else {
            HitRecord rec;
            if (intersectObject(obj, ray, ray.tmax, rec)) crossings.push_back({rec.t, rec.normal});
        }
        const Material &m = scene_.materials[obj.material];
        for (const auto &crossing : crossings) {
            if (m.type == Material::Specular_Refraction_Type) {
                if (mistake("glass-no-shadow")) continue;
                const Real r = (m.eta - 1) / (m.eta + 1), r0 = r * r;
                const Real kr = r0 + (1 - r0) * std::pow(1 - std::fabs(dot(d, crossing.second)), 5);
                through = through * (1 - kr);
            } else if (m.type == Material::Perfect_Specular_Type) {
                through = mul(through, m.kr);
            } else {
                return vec3();
            }
        }
    }
    return through;
}
#endif

// SPEC 2.6: true when the hit lies in an odd checker cell (colour2). *edge receives the
// distance to the nearest cell edge in cell units.
bool RecursiveRayTracer::checkerCell(const Object &obj, const HitRecord &record,
                                     const vec3 &hitPos, const Material &m, Real *edge) const {
    Real u, v;
    if (obj.kind == Object::Quad) {
        u = record.u * length(obj.b);
        v = record.v * length(obj.c);
    } else {  // plane: the two world coordinates other than the normal's largest component
        const vec3 &n = obj.N;
        int axis = 0;
        if (std::fabs(n.y) > std::fabs(n[axis])) axis = 1;
        if (std::fabs(n.z) > std::fabs(n[axis])) axis = 2;
        int ua = axis == 0 ? 1 : 0, va = axis == 2 ? 1 : 2;
        u = hitPos[ua];
        v = hitPos[va];
    }
    Real fu = u / m.check_size, fv = v / m.check_size;
    Real iu = std::floor(fu), iv = std::floor(fv);
    if (edge) {
        Real du = fu - iu, dv = fv - iv;
        *edge = std::min({du, 1 - du, dv, 1 - dv});
    }
    long long parity = (long long)iu + (long long)iv;
    return (parity & 1) != 0;
}

vec3 RecursiveRayTracer::localIllumination(const Material &m, const HitRecord &record,
                                           const vec3 &hitPos, const Ray &ray, Aov *aov) const {
    const Object &obj = scene_.objects[record.object];
    vec3 kd = m.kd;
    if (m.checker) {
        Real edge;
        bool odd = checkerCell(obj, record, hitPos, m, &edge);
        if (odd) kd = m.color2;
        if (aov) Aov::mix(aov->cell_hash, odd ? 2u : 1u);
    }
    const vec3 ka = m.has_ka ? m.ka : kd;  // ka follows kd cell by cell
    const vec3 ks = m.type == Material::Blinn_Phong_Type ? m.ks : vec3(0, 0, 0);

    const vec3 &d = ray.getUnitDir();
    const vec3 &N = record.normal;
    const vec3 Ns = dot(d, N) < 0 ? N : -N;  // shade the side that is seen
    const vec3 V = -d;

    vec3 I = mistake("ambient-per-light") ? vec3() : mul(ka, scene_.ambient);
    for (const Light &light : scene_.lights) {
        // L: unit direction to the light; the shadow ray is offset from the surface along N.
        vec3 L, Il = light.intensity;
        if (light.directional) {
            L = -light.direction;
        } else {
            const vec3 toLight = light.position - hitPos;
            const Real dist = length(toLight);
            L = toLight / dist;
            if (light.inverse_square)
                Il = Il / (mistake("falloff-distance") ? dist : dist * dist);
        }
        const Real radius = hitRadius(record);
        const Ray shadow = light.directional ? spawn_ray(hitPos, N, L, radius)
                                             : spawn_ray_to(hitPos, N, light.position, radius);
        if (mistake("ambient-per-light")) I += mul(ka, scene_.ambient);
        const Real NsL = dot(Ns, L);
        if (aov) aov->min_nsl = std::min(aov->min_nsl, std::fabs(NsL));
        if (NsL <= 0) continue;
        vec3 through(1, 1, 1);  // what of the light reaches the hit
#ifdef RTFIT_MISTAKES
        if (mistake("shadow-transmits")) {
            through = transmitted(shadow);
            if (aov) Aov::mix(aov->vis_hash, isZero(through) ? 2u : 1u);
            if (isZero(through)) continue;
        } else
#endif
        {
            const bool blocked = occluded(shadow);
            if (aov) Aov::mix(aov->vis_hash, blocked ? 2u : 1u);
            if (blocked) continue;
        }
        vec3 term = kd * NsL;
        if (m.type == Material::Blinn_Phong_Type) {
            const vec3 H = normalize(L + V);
            term += ks * std::pow(std::max<Real>(0, dot(Ns, H)), m.shininess);
        }
        I += mul(mul(Il, through), term);
    }
    return I;
}

// --aov bookkeeping for one hit along the ray tree.
void RecursiveRayTracer::noteHit(Aov &aov, const Ray &ray, const HitRecord &record,
                                 const vec3 &hitPos) const {
    const Object &obj = scene_.objects[record.object];
    const Material &m = scene_.materials[obj.material];
    const Real cosine = std::fabs(dot(ray.getUnitDir(), record.normal));
    Real edge = 1;
    if (m.checker) checkerCell(obj, record, hitPos, m, &edge);
    Aov::mix(aov.hit_hash, (uint32_t)record.object);
    aov.min_cos = std::min(aov.min_cos, cosine);
    aov.min_edge = std::min(aov.min_edge, edge);
    if (aov.first) {
        aov.first = false;
        aov.first_id = record.object;
        aov.first_cos = cosine;
        aov.first_edge = edge;
    }
}

vec3 RecursiveRayTracer::traceRec(const Ray &ray, int recursionDepth, Aov *aov) const {
    // Rays cut off by the depth limit see the background.
    if (recursionDepth > max_recursion_depth) {
        if (aov) Aov::mix(aov->hit_hash, 0xFFFFFFFEu);
        return scene_.background;
    }
    // Find the closest hit, or return the background.
    HitRecord record;
    if (!intersect(ray, record)) {
        if (aov) {
            Aov::mix(aov->hit_hash, 0xFFFFFFFFu);
            aov->first = false;
        }
        return scene_.background;
    }
    const vec3 hitPos = ray.getPosition(record.t);
    const Object &obj = scene_.objects[record.object];
    const Material *material = &scene_.materials[obj.material];
    const Real radius = hitRadius(record);  // scales the secondary-ray offset

    if (aov) noteHit(*aov, ray, record, hitPos);

    if (material->type == Material::Perfect_Specular_Type) {
        // Get the reflectance kr of the object the ray hit.
        const vec3 kr = material->kr;
        // Compute the direction d of perfect specular reflection (eq. 1).
        const vec3 L = ray.getUnitDir();
        const vec3 N = record.normal;
        const vec3 d = mistake("mirror-sign") ? normalize(L + 2 * dot(L, N) * N)
                                              : L - 2 * dot(L, N) * N;
        // Trace a ray recursively in direction d and get the colour Ir at its hit.
        const vec3 Ir = traceRec(spawn_ray(hitPos, record.normal, d, radius), recursionDepth + 1,
                                 aov);
        // Return kr and Ir multiplied element by element (eq. 2).
        return mul(kr, Ir);
    } else if (material->type == Material::Specular_Refraction_Type) {
        // Get the refractive index eta of the object the ray hit.
        Real eta = material->eta;
        // Get the normal N at the hit.
        vec3 N = record.normal;
        // Get the incident direction L of the ray.
        const vec3 L = ray.getUnitDir();
        // If the ray leaves the object into the air: eta = 1/eta, N = -N.
        if (dot(L, N) > 0) {
            if (!mistake("eta-not-inverted")) eta = 1 / eta;
            if (!mistake("normal-not-flipped")) N = -N;
        }
        const Real n = eta;                     // relative refractive index n = n2/n1
        const Real c = -dot(L, N);              // eq. 6
        const Real g2 = n * n + c * c - 1;      // eq. 7, before the square root
        const vec3 R = L + 2 * c * N;           // eq. 5
        if (g2 <= 0 && !mistake("no-tir")) {
            // Total internal reflection: trace the mirrored ray and return its colour Ir.
            if (aov) Aov::mix(aov->hit_hash, 0xFFFFFFFDu);
            return traceRec(spawn_ray(hitPos, record.normal, R, radius), recursionDepth + 1,
                                 aov);
        }
        const Real g = std::sqrt(g2);  // NaN for g2 < 0 (only with the mistake no-tir)
        // Compute the Fresnel coefficient kr.
        Real kr;
        if (exact_fresnel_) {  // eq. 11
            const Real a = (c - g) / (c + g);
            const Real b = (n * n * c - g) / (n * n * c + g);
            kr = 0.5 * (a * a + b * b);
        } else {               // Schlick, eqs. 12-13, with the incident-side cosine c
            const Real r0 = mistake("schlick-wrong-r0") ? (n - 1) / (n + 1)
                                                        : ((n - 1) / (n + 1)) * ((n - 1) / (n + 1));
            const Real cosine = mistake("schlick-wrong-cosine") ? g / n : c;
            kr = r0 + (1 - r0) * std::pow(1 - cosine, 5);
        }
        // Trace the mirrored ray recursively and get the colour Ir at its hit.
        const vec3 Ir = traceRec(spawn_ray(hitPos, record.normal, R, radius), recursionDepth + 1,
                                 aov);
        // Trace the refracted ray recursively and get the colour It at its hit (eq. 4).
        const vec3 T = (L + (c - g) * N) / n;
        const vec3 It = traceRec(spawn_ray(hitPos, record.normal, T, radius), recursionDepth + 1,
                                 aov);
        // Blend Ir and It with the Fresnel coefficient kr (eqs. 8-9) and return.
        Real wr = kr, wt = 1 - kr;
        if (mistake("fresnel-swapped")) {
            wr = 1 - kr;
            wt = kr;
        }
        if (mistake("no-one-minus-f")) wt = 1;
        return wr * Ir + wt * It;
    } else if (material->type == Material::Emissive_Type) {
        // Emissive surfaces show their radiance from both sides and light nothing else.
        const bool odd = material->checker && checkerCell(obj, record, hitPos, *material, nullptr);
        if (aov && material->checker) Aov::mix(aov->cell_hash, odd ? 2u : 1u);
        return odd ? material->color2 : material->radiance;
    }
    // Diffuse and Blinn-Phong: local illumination, no recursion.
    return localIllumination(*material, record, hitPos, ray, aov);
}

// SPEC 2 camera: the ray through image position (x, y) ∈ [0, W] × [0, H].
vec3 RecursiveRayTracer::primaryDirection(Real x, Real y) const {
    const Real W = scene_.width, H = scene_.height, th = tan_half_;
    if (mistake("fov-axis"))  // tan(fovy/2) across the width, scaled by H/W up the height
        return normalize(f_ + (2 * x / W - 1) * th * r_ + (1 - 2 * y / H) * th * (H / W) * u_);
    return normalize(f_ + (2 * x / W - 1) * th * (W / H) * r_ + (1 - 2 * y / H) * th * u_);
}

// ---------------------------------------------------------------------------------------------
// PFM output and main
// ---------------------------------------------------------------------------------------------

// Write a little-endian RGB PFM (rows bottom to top) atomically: a temporary file, then rename.
static bool writePfm(const std::string &path, int W, int H, const std::vector<float> &rgb) {
    const std::string tmp = path + ".tmp";
    FILE *f = std::fopen(tmp.c_str(), "wb");
    if (!f) return false;
    std::fprintf(f, "PF\n%d %d\n-1.0\n", W, H);
    bool ok = true;
    for (int j = H - 1; j >= 0; j--)  // PFM stores the bottom row first
        ok = ok && std::fwrite(&rgb[(size_t)j * W * 3], sizeof(float), (size_t)W * 3, f) ==
                       (size_t)W * 3;
    ok = (std::fclose(f) == 0) && ok;
    if (!ok || std::rename(tmp.c_str(), path.c_str()) != 0) {
        std::remove(tmp.c_str());
        return false;
    }
    return true;
}

static int usage(const char *prog) {
    std::fprintf(stderr,
                 "usage: %s SCENE.cfg OUT.pfm [--fresnel schlick|exact] [--aov AOV.pfm] "
                 "[--stats]"
#ifdef RTFIT_MISTAKES
                 " [--mistake ID]..."
#endif
                 "\n", prog);
    return 2;
}

int main(int argc, char **argv) {
    static_assert(sizeof(float) == 4, "PFM needs 32-bit floats");
    {
        const uint16_t one = 1;
        unsigned char b;
        std::memcpy(&b, &one, 1);
        if (b != 1) {
            std::fprintf(stderr, "this program writes little-endian PFM on little-endian hosts\n");
            return 2;
        }
    }
    std::vector<std::string> pos;
    bool exact = false;
    std::string aov_path;
    bool stats = false;
    for (int i = 1; i < argc; i++) {
        std::string a = argv[i];
        if (a == "--fresnel" && i + 1 < argc) {
            std::string v = argv[++i];
            if (v == "exact") exact = true;
            else if (v != "schlick") return usage(argv[0]);
        } else if (a == "--stats") {
            stats = true;
        } else if (a == "--aov" && i + 1 < argc) {
            aov_path = argv[++i];
#ifdef RTFIT_MISTAKES
        } else if (a == "--mistake" && i + 1 < argc) {
            const std::string id = argv[++i];
            bool known = false;
            std::string valid;
            for (const char *m : MistakeIds) {
                known = known || id == m;
                valid += (valid.empty() ? "" : ", ") + std::string(m);
            }
            if (!known) {
                std::fprintf(stderr, "unknown mistake '%s'; valid: %s\n", id.c_str(),
                             valid.c_str());
                return 2;
            }
            mistakes_on.insert(id);
#endif
        } else if (a.size() > 1 && a[0] == '-') {
            return usage(argv[0]);
        } else {
            pos.push_back(a);
        }
    }
    if (pos.size() != 2) return usage(argv[0]);

    std::ifstream in(pos[0], std::ios::binary);
    if (!in) {
        std::fprintf(stderr, "%s: cannot read the file\n", pos[0].c_str());
        return 1;
    }
    std::stringstream buf;
    buf << in.rdbuf();
    Scene scene;
    try {
        scene = Parser(pos[0], buf.str()).parse();
    } catch (const ParseError &e) {
        std::fprintf(stderr, "%s:%d: %s\n", pos[0].c_str(), e.line, e.message.c_str());
        return 1;
    }

    const int W = scene.width, H = scene.height;
    const bool want_aov = !aov_path.empty();
    std::vector<float> image((size_t)W * H * 3);
    std::vector<float> aov_img(want_aov ? (size_t)W * H * 9 : 0);
    RecursiveRayTracer tracer(scene, exact);

    // One ray through each pixel centre; OpenMP shares out the rows.
    auto renderPixel = [&](int i, int j) {
        const Ray ray(scene.eye, tracer.primaryDirection(i + 0.5, j + 0.5));
        Aov aov;
        const vec3 I = tracer.traceRec(ray, 0, want_aov ? &aov : nullptr);
        float *px = &image[((size_t)j * W + i) * 3];
        px[0] = (float)I.x;
        px[1] = (float)I.y;
        px[2] = (float)I.z;
        if (want_aov) {
            const Real planes[3][3] = {
                {aov.first_id, aov.first_cos, aov.first_edge},
                {Aov::fold(aov.hit_hash), aov.min_cos, aov.min_edge},
                {Aov::fold(aov.vis_hash), aov.min_nsl, Aov::fold(aov.cell_hash)}};
            for (int k = 0; k < 3; k++)
                for (int ch = 0; ch < 3; ch++)
                    aov_img[(((size_t)k * H + j) * W + i) * 3 + ch] = (float)planes[k][ch];
        }
    };
    const auto start = std::chrono::steady_clock::now();
    unsigned long long rays = 0, shadow_rays = 0;
    int threads = 1;
#pragma omp parallel reduction(+ : rays, shadow_rays)
    {
#ifdef _OPENMP
#pragma omp single
        threads = omp_get_num_threads();
#endif
        RecursiveRayTracer::counters = RecursiveRayTracer::Counters();
#pragma omp for schedule(dynamic)
        for (int j = 0; j < H; j++)
            for (int i = 0; i < W; i++) renderPixel(i, j);
        rays += RecursiveRayTracer::counters.rays;
        shadow_rays += RecursiveRayTracer::counters.shadow_rays;
    }
    const double seconds =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    if (stats)
        std::printf("render_seconds %.6f rays %llu shadow_rays %llu threads %d\n", seconds,
                    rays, shadow_rays, threads);

    if (!writePfm(pos[1], W, H, image)) {
        std::fprintf(stderr, "%s: cannot write the file\n", pos[1].c_str());
        return 3;
    }
    if (want_aov && !writePfm(aov_path, W, 3 * H, aov_img)) {
        std::fprintf(stderr, "%s: cannot write the file\n", aov_path.c_str());
        return 3;
    }
    return 0;
}
