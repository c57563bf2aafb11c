// qpOASES's online active-set hot start, bound for the benchmark (tools/qpoases_hot.py loads
// it with ctypes; issue 28). One qpOASES::QProblem per handle with the MPC options
// (Options::setToMPC, printLevel PL_NONE). The caller's vectors (g, lb, ub, lbA, ubA, the
// answer x and the working-set count) are bound once (qpo_bind); qpo_init(H, A) then starts
// cold (H and A copied here: qpOASES keeps a shallow copy of both) and qpo_hotstart, one
// argument, each step reads the bound vectors as they are then: the call passes no
// arguments it need not, as a binding written into the daemon would. Bounds are copied with
// +-inf clipped to qpOASES's INFTY (1e20, "no bound"). Every entry point returns qpOASES's
// returnValue (SUCCESSFUL_RETURN = 0) or a negative number for a failure of the binding
// itself; no C++ exception crosses the C boundary.
//
// Build (what tools/qpoases_hot.py runs; PREFIX = cmeel-qpoases's cmeel.prefix):
//   g++ -O2 -std=c++11 -Wall -shared -fPIC -isystem $PREFIX/include tools/qpoases_hot.cpp
//       -L$PREFIX/lib -lqpOASES -Wl,-rpath,$PREFIX/lib -o qpoases_hot.so
#include <qpOASES.hpp>

#include <new>
#include <vector>

USING_NAMESPACE_QPOASES

namespace {

struct Hot {
    Hot(int nv, int nc, int nwsr_max)
        : qp(nv, nc), nv(nv), nc(nc), nwsr_max(nwsr_max), h(nv * nv), a(nv * nc), lb(nv),
          ub(nv), lba(nc), uba(nc) {}
    QProblem qp;
    int nv, nc, nwsr_max;                        // nwsr_max: working-set changes per call
    std::vector<real_t> h, a, lb, ub, lba, uba;  // H and A (kept alive), clipped bounds
    // the caller's buffers (qpo_bind): gradient, bounds, answer, working-set changes
    const double *g = nullptr, *lb_in = nullptr, *ub_in = nullptr, *lba_in = nullptr,
                 *uba_in = nullptr;
    double* x = nullptr;
    int* nwsr = nullptr;
};

// n values of src into dst with +-inf (and beyond +-INFTY) as +-INFTY
void clipped(real_t* dst, const double* src, int n) {
    for (int i = 0; i < n; ++i) {
        const double v = src[i];
        dst[i] = v > INFTY ? INFTY : (v < -INFTY ? -INFTY : v);
    }
}

void bounds(Hot* s) {
    clipped(s->lb.data(), s->lb_in, s->nv);
    clipped(s->ub.data(), s->ub_in, s->nv);
    clipped(s->lba.data(), s->lba_in, s->nc);
    clipped(s->uba.data(), s->uba_in, s->nc);
}

// After init or hotstart: the working-set changes, the answer when it succeeded.
int finish(Hot* s, returnValue r, int_t nwsr) {
    *s->nwsr = nwsr;
    if (r == SUCCESSFUL_RETURN) s->qp.getPrimalSolution(s->x);
    return r;
}

}  // namespace

extern "C" {

// A QProblem for nv variables and nc rows with the MPC options, each init or hotstart
// allowed nwsr_max working-set changes (qpOASES's nWSR; no CPU-time limit); NULL if it
// cannot be made.
void* qpo_create(int nv, int nc, int nwsr_max) {
    if (nv <= 0 || nc < 0 || nwsr_max <= 0) return nullptr;
    try {
        Hot* s = new Hot(nv, nc, nwsr_max);
        Options o;
        o.setToMPC();
        o.printLevel = PL_NONE;
        s->qp.setOptions(o);
        return s;
    } catch (...) {
        return nullptr;
    }
}

// The caller's buffers every qpo_init and qpo_hotstart reads (g: nv, lb and ub: nv, lbA and
// ubA: nc) and writes (x: nv, the answer, only on success; nwsr: working-set changes); they
// must outlive the handle's use.
int qpo_bind(void* p, const double* g, const double* lb, const double* ub, const double* lba,
             const double* uba, int* nwsr, double* x) {
    Hot* s = static_cast<Hot*>(p);
    if (s == nullptr || !g || !lb || !ub || (s->nc && (!lba || !uba)) || !nwsr || !x)
        return -1;
    s->g = g, s->lb_in = lb, s->ub_in = ub, s->lba_in = lba, s->uba_in = uba;
    s->nwsr = nwsr, s->x = x;
    return 0;
}

// Cold start with H (nv x nv) and A (nc x nv), row-major, and the bound vectors.
int qpo_init(void* p, const double* h, const double* a) {
    Hot* s = static_cast<Hot*>(p);
    if (s == nullptr || s->x == nullptr) return -1;
    try {
        for (int i = 0; i < s->nv * s->nv; ++i) s->h[i] = h[i];
        for (int i = 0; i < s->nv * s->nc; ++i) s->a[i] = a[i];
        bounds(s);
        int_t n = s->nwsr_max;
        const returnValue r = s->qp.init(s->h.data(), s->g, s->a.data(), s->lb.data(),
                                         s->ub.data(), s->lba.data(), s->uba.data(), n);
        return finish(s, r, n);
    } catch (...) {
        return -2;
    }
}

// Hot start from the last working set with the bound vectors' current g and bounds (H and A
// unchanged since qpo_init).
int qpo_hotstart(void* p) {
    Hot* s = static_cast<Hot*>(p);
    if (s == nullptr || s->x == nullptr) return -1;
    try {
        bounds(s);
        int_t n = s->nwsr_max;
        const returnValue r = s->qp.hotstart(s->g, s->lb.data(), s->ub.data(), s->lba.data(),
                                             s->uba.data(), n);
        return finish(s, r, n);
    } catch (...) {
        return -2;
    }
}

// qpOASES's QProblemStatus of the handle (QPS_SOLVED = 5, ...).
int qpo_status(void* p) { return p ? static_cast<int>(static_cast<Hot*>(p)->qp.getStatus()) : -1; }

// qpOASES's text for a returnValue (a static string).
const char* qpo_message(int code) {
    if (code < 0) return "qpoases_hot: no handle or a C++ exception";
    return MessageHandling::getErrorCodeMessage(static_cast<returnValue>(code));
}

// The returnValue codes the adapter maps: success, too many working-set changes, and the
// three infeasibility ones (hot start, init, QP).
void qpo_codes(int* out) {
    out[0] = SUCCESSFUL_RETURN;
    out[1] = RET_MAX_NWSR_REACHED;
    out[2] = RET_HOTSTART_STOPPED_INFEASIBILITY;
    out[3] = RET_INIT_FAILED_INFEASIBILITY;
    out[4] = RET_QP_INFEASIBLE;
}

void qpo_free(void* p) { delete static_cast<Hot*>(p); }

}  // extern "C"
