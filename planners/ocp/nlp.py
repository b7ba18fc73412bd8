"""Transcription of the waiter OCP into an NLP for IPOPT, with hand-assembled sparse derivatives.

The decision vector is w = (t_e, X, U): the final time, the scaled chain states at the n + 1
nodes (column-major, node after node) and the scaled jerks of the n intervals. The constraints are
g = (shooting defects, node constraints, end-level rows). The node constraints (joint velocities,
wrist accelerations, torques and friction cones) are one SX function of a node's state; its
Jacobian and its Lagrangian Hessian are generated once, as SX functions of one node, mapped over the
nodes and laid out block-diagonally (``sparsity_cast``), which is several times cheaper than AD
through the mapped MX graph; compiled to C they are about ten times cheaper again. The small rest
(defects, cost, end rows) is differentiated by CasADi over the mapped MX step function.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from waiter_env.interrupts import noting_interrupts

X_DIM, U_DIM = 12, 4
# decision variable = physical value / scale
X_SCALE = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 5.0, 5.0, 5.0, 10.0, 50.0, 50.0, 50.0])
U_SCALE = np.array([100.0, 500.0, 500.0, 500.0])


@dataclass(frozen=True)
class NodeModel:
    """The per-node pieces the transcription needs, as CasADi SX functions of the full state x (12,).

    constraints(x, p) -> g (n_rows,) with the parameter vector p (mu per cup, the load);
    end_rows(x) -> (2,) tray normal x, y components.
    """

    constraints: ca.Function
    end_rows: ca.Function


def chain_step(x, u, h):
    """Exact solution of the integrator chain (eq. 22) over h with constant jerk u."""
    p, pd, pdd = x[0:4, :], x[4:8, :], x[8:12, :]
    return ca.vertcat(p + pd * h + pdd * h**2 / 2 + u * h**3 / 6, pd + pdd * h + u * h**2 / 2, pdd + u * h)


class Transcription:
    """Direct multiple shooting of the chain over n intervals with free final time.

    Args:
        node: the node constraint and end-row functions.
        n: shooting intervals; k_jerk: the weight of u^T u (eq. 23).
        x_free, u_free: which of the 12 states / 4 inputs are decision variables (the level-tray
            OCP moves s only); the others are identically 0.
        n_params: length of the parameter vector passed to ``node.constraints``.
        compile_nodes: compile the three per-node functions to C (about 10x faster than CasADi's
            virtual machine, about 1 s of gcc -O0); falls back to the virtual machine without a
            C compiler.
    """

    def __init__(self, node: NodeModel, n: int, k_jerk: float, x_free, u_free, n_params: int,
                 compile_nodes: bool = True):
        self.n, self.k_jerk = n, k_jerk
        self.x_free, self.u_free = np.asarray(x_free), np.asarray(u_free)
        self.nx, self.nu = len(self.x_free), len(self.u_free)
        self.n_params = n_params
        self.n_rows = node.constraints.size1_out(0)
        self.n_w = 1 + self.nx * (n + 1) + self.nu * n
        self.n_defects = self.nx * n
        self.n_g = self.n_defects + self.n_rows * (n + 1) + 2
        self.x_scale = X_SCALE[self.x_free]
        self.u_scale = U_SCALE[self.u_free]
        self._node_functions(node)
        self.g_node_symbolic = self.g_node  # differentiable, for what nlpsol derives itself
        self.compiled = False
        if compile_nodes:
            compiled = compile_functions([self.g_node, self.jac_node, self.hess_node])
            if compiled is not None:
                self.g_node, self.jac_node, self.hess_node = compiled
                self.compiled = True
        self._assemble(node)

    # --- pieces -----------------------------------------------------------------------------
    def full_state(self, xs):
        """Physical state (12, ...) from scaled free states (nx, ...)."""
        sel = ca.DM(np.eye(X_DIM)[:, self.x_free])
        return sel @ (xs * ca.DM(self.x_scale))

    def full_input(self, us):
        sel = ca.DM(np.eye(U_DIM)[:, self.u_free])
        return sel @ (us * ca.DM(self.u_scale))

    def _node_functions(self, node: NodeModel) -> None:
        xs = ca.SX.sym("xs", self.nx)
        mu = ca.SX.sym("mu", self.n_params)
        lam = ca.SX.sym("lam", self.n_rows)
        g = node.constraints(self.full_state(xs), mu)
        opts = {"cse": True}
        self.g_node = ca.Function("g_node", [xs, mu], [g], opts)
        self.jac_node = ca.Function("jac_node", [xs, mu], [ca.jacobian(g, xs)], opts)
        hess = ca.hessian(ca.dot(lam, g), xs)[0]
        self.hess_node = ca.Function("hess_node", [xs, mu, lam], [ca.triu(hess)], opts)

    def _rest_expressions(self, node: NodeModel, w, lam_f, lam):
        """Cost, defects and end rows with their derivatives, as MX over the mapped step function."""
        n = self.n
        T, Xs, Us = self.split(w)
        X, U = self.full_state(Xs), self.full_input(Us)
        h = T / n
        step = self._step_function()
        x_next = step.map(n)(X[:, :-1], U, h) / ca.DM(X_SCALE)
        defects = Xs[:, 1:] - x_next[self.x_free.tolist(), :]
        g_rest = ca.vertcat(ca.vec(defects), node.end_rows(X[:, -1]))
        f = T + self.k_jerk * h * ca.sumsqr(U)  # eq. (23): integral of 1 + k u^T u
        hess = ca.hessian(lam_f * f + ca.dot(lam, g_rest), w)[0]
        return f, ca.gradient(f, w), g_rest, ca.jacobian(g_rest, w), ca.triu(hess)

    @staticmethod
    def _step_function() -> ca.Function:
        x, u, h = ca.SX.sym("x", X_DIM), ca.SX.sym("u", U_DIM), ca.SX.sym("h")
        return ca.Function("chain_step", [x, u, h], [chain_step(x, u, h)])

    def split(self, w):
        """t_e, scaled states (nx, n+1) and scaled inputs (nu, n) of a decision vector."""
        n, nx, nu = self.n, self.nx, self.nu
        T = w[0]
        Xs = ca.reshape(w[1:1 + nx * (n + 1)], nx, n + 1)
        Us = ca.reshape(w[1 + nx * (n + 1):], nu, n)
        return T, Xs, Us

    def _block_diagonal(self, mapped, block: ca.Sparsity, offset: tuple[int, int], shape: tuple[int, int]):
        """The horizontally mapped blocks laid out on a diagonal starting at ``offset`` in ``shape``."""
        bd = ca.diagcat(*[ca.DM(block, 1.0)] * (self.n + 1)).sparsity()
        diag = ca.sparsity_cast(mapped, bd)
        (r0, c0), (nr, nc) = offset, shape
        r1, c1 = r0 + diag.shape[0], c0 + diag.shape[1]
        middle = ca.horzcat(ca.MX(diag.shape[0], c0), diag, ca.MX(diag.shape[0], nc - c1))
        return ca.vertcat(ca.MX(r0, nc), middle, ca.MX(nr - r1, nc))

    def _assemble(self, node: NodeModel) -> None:
        n, m, nd = self.n, self.n_rows, self.n_defects
        w = ca.MX.sym("w", self.n_w)
        p = ca.MX.sym("p", self.n_params)
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", self.n_g)
        lam_nodes = ca.reshape(lam_g[nd:nd + m * (n + 1)], m, n + 1)
        lam_rest = ca.vertcat(lam_g[:nd], lam_g[nd + m * (n + 1):])
        f, grad_f, g_rest, J_rest, H_rest = self._rest_expressions(node, w, lam_f, lam_rest)
        _, Xs, _ = self.split(w)
        P = ca.repmat(p, 1, n + 1)
        g = ca.vertcat(g_rest[:nd], ca.vec(self.g_node.map(n + 1)(Xs, P)), g_rest[nd:])
        g_sym = ca.vertcat(g_rest[:nd], ca.vec(self.g_node_symbolic.map(n + 1)(Xs, P)), g_rest[nd:])
        J_nodes = self._block_diagonal(self.jac_node.map(n + 1)(Xs, P), self.jac_node.sparsity_out(0),
                                       (0, 1), (m * (n + 1), self.n_w))
        J = ca.vertcat(J_rest[:nd, :], J_nodes, J_rest[nd:, :])
        H_nodes = self._block_diagonal(self.hess_node.map(n + 1)(Xs, P, lam_nodes),
                                       self.hess_node.sparsity_out(0), (1, 1), (self.n_w, self.n_w))
        self.nlp = {"x": w, "p": p, "f": f, "g": g_sym}
        self.derivatives = {
            "grad_f": ca.Function("nlp_grad_f", [w, p], [f, grad_f]),
            "jac_g": ca.Function("nlp_jac_g", [w, p], [g, J]),
            "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [H_rest + H_nodes]),
        }

    # --- numeric packing ----------------------------------------------------------------------
    def pack(self, T: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Decision vector from t_e, physical node states X (12, n+1) and jerks U (4, n)."""
        xs = X[self.x_free] / self.x_scale[:, None]
        us = U[self.u_free] / self.u_scale[:, None]
        return np.concatenate([[T], xs.ravel("F"), us.ravel("F")])

    def unpack(self, w: np.ndarray):
        """t_e, physical node states (n+1, 12) and jerks (n, 4) of a decision vector."""
        w = np.asarray(w, float).ravel()
        n, nx, nu = self.n, self.nx, self.nu
        xs = w[1:1 + nx * (n + 1)].reshape(n + 1, nx) * self.x_scale
        us = w[1 + nx * (n + 1):].reshape(n, nu) * self.u_scale
        X = np.zeros((n + 1, X_DIM))
        U = np.zeros((n, U_DIM))
        X[:, self.x_free], U[:, self.u_free] = xs, us
        return float(w[0]), X, U


class TranscriptionCache:
    """Transcriptions kept by what they compute, the last ``size`` of them.

    The key is the serialized node functions (every constant of the robot, the path and the
    limits is in them) with the transcription's settings, so two OCPs that differ only in their
    parameters (mu, the cup points, the payload) share one transcription and its compiled C:
    a bench worker compiles once for a whole randomized family.
    """

    def __init__(self, size: int = 4):
        if size < 1:
            raise ValueError(f"TranscriptionCache size must be >= 1, got {size}")
        self.size = size
        self.built = 0  # transcriptions built (and compiled) so far
        self._items: OrderedDict = OrderedDict()

    @staticmethod
    def key(node: NodeModel, *settings) -> str:
        digest = hashlib.sha256(repr(settings).encode())
        for f in (node.constraints, node.end_rows):
            digest.update(f.serialize().encode())
        return digest.hexdigest()

    def get(self, node: NodeModel, n: int, k_jerk: float, x_free, u_free, n_params: int,
            compile_nodes: bool = True) -> "Transcription":
        """The transcription of these arguments: kept, or built now (``Transcription``'s arguments)."""
        key = self.key(node, n, k_jerk, np.asarray(x_free).tolist(), np.asarray(u_free).tolist(), n_params,
                       compile_nodes)
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        built = Transcription(node, n, k_jerk, x_free, u_free, n_params, compile_nodes)
        self.built += 1
        self._items[key] = built
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return built


JIT_CACHE_FILES = 60  # compiled libraries kept in the cache folder, the newest


def jit_cache_dir() -> Path:
    """Where compiled node functions are kept: $WAITER_CACHE_DIR, else $XDG_CACHE_HOME/waiter/jit
    (~/.cache/waiter/jit)."""
    if os.environ.get("WAITER_CACHE_DIR"):
        return Path(os.environ["WAITER_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "waiter" / "jit"


def compile_functions(functions: list[ca.Function], flags: tuple[str, ...] = ("-O0",),
                      cache_dir: Path | None = None) -> list[ca.Function] | None:
    """The functions generated as C, compiled with the system's cc and loaded back; None if no cc.

    Each function is its own library, all compiled at once (parallel gcc processes). The libraries
    are kept in ``cache_dir`` (default ``jit_cache_dir()``) under the hash of their C source, the
    compiler, its flags and CasADi's version, so the next process that needs the same code (the
    next ``waiter plan``, another bench worker on the machine) loads it instead of compiling. A
    lock file lets one of several processes compile while the others wait for it. Without a
    writable cache folder they are compiled in a temporary one, as before.
    """
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    with tempfile.TemporaryDirectory(prefix="waiter_jit_") as tmp:
        sources = [_generate(f, Path(tmp)) for f in functions]
        key = hashlib.sha256(repr((cc, flags, ca.__version__)).encode())
        for source in sources:
            key.update(source.read_bytes())
        folder = _writable(cache_dir or jit_cache_dir()) or Path(tmp)
        libraries = [folder / f"{f.name()}_{key.hexdigest()[:24]}.so" for f in functions]
        with _locked(folder / f"{key.hexdigest()[:24]}.lock"):
            missing = [(src, lib) for src, lib in zip(sources, libraries) if not lib.is_file()]
            if not _compile(cc, flags, missing):
                return None
        if folder != Path(tmp):
            _prune(folder, keep=JIT_CACHE_FILES)
        return [ca.external(f.name(), str(lib)) for f, lib in zip(functions, libraries)]


def _generate(f: ca.Function, folder: Path) -> Path:
    source = folder / f"{f.name()}.c"
    gen = ca.CodeGenerator(source.name, {"with_header": False})
    gen.add(f)
    gen.generate(str(folder) + "/")
    return source


def _compile(cc: str, flags: tuple[str, ...], jobs: list[tuple[Path, Path]]) -> bool:
    """Compile each (source, library) at once, each library written under a temporary name and
    renamed, so no process ever loads a half-written one; False if cc failed."""
    running = []
    with noting_interrupts():  # a Ctrl-C during a fork lands in its hooks, which only report it
        for source, library in jobs:
            partial = library.with_name(f".{library.name}.{os.getpid()}.tmp")
            running.append((partial, library, subprocess.Popen(
                [cc, "-fPIC", "-shared", *flags, str(source), "-o", str(partial), "-lm"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)))
    ok = True
    for partial, library, job in running:
        if job.wait() == 0:
            os.replace(partial, library)
        else:
            ok = False
            partial.unlink(missing_ok=True)
    return ok


def _writable(folder: Path) -> Path | None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK) else None


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive lock on ``path`` for the block (fcntl; no lock where there is no fcntl)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _prune(folder: Path, keep: int) -> None:
    """Remove all but the newest ``keep`` libraries (and their locks). A library another process
    has loaded stays mapped in it."""
    libraries = sorted(folder.glob("*.so"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in libraries[keep:]:
        old.unlink(missing_ok=True)
        old.with_name(f"{old.stem.rsplit('_', 1)[-1]}.lock").unlink(missing_ok=True)
