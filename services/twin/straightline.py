"""Straight-line programs: write a small-matrix computation once, run it on a fleet or on one vessel.

``trace`` calls a function with symbols in place of numbers and records every scalar operation
it makes, one assignment a line, folding away the structural zeros and ones of its matrices as
it goes (C = [I_m 0], the sparse Jacobians: a product with a structural zero never reaches the
program), sharing repeated subexpressions and dropping what no output needs. ``Program`` compiles
the source twice:

- ``vector``: numpy's functions, each symbol one (V,) array, each line one vectorised
  operation over V vessels (no (V, n, n) matmuls, no batched LAPACK calls: at n = 5 those cost
  ~1-3 ms per call at V = 10 000, as much as a hundred elementwise lines). Not every line costs
  the same: at V = 10 000 a product is ~5-10 us, np.where on a mixed mask ~110 us (it branches),
  cos or sin ~300-450 us, np.remainder ~700 us; so the filter blends with 0/1 factors where a
  mask varies between vessels, and angles wrap with floor;
- ``scalar``: math's functions on Python floats, so one vessel's step is a few hundred float
  operations rather than ~80 numpy calls on 4 x 4 arrays (~1-5 us each). Python float division
  by zero and math domain errors raise (ArithmeticError, ValueError) where numpy gives inf/NaN.

The AEKF bank runs neither: it runs the same lines compiled to one loop over its vessels
(``Program.statements``, services.twin.compiled). ``vector`` and ``scalar`` are the plain-Python
references that loop is held to (tests/test_compiled.py, tests/test_aekf.py), and what a
program runs on where nothing is compiled.

``Program.outputs`` names the outputs (when the traced function returns a dict) and
``Program.render`` prints the program for a reader, inputs and outputs by name.

The traced function reaches the math through ``xp`` (cos, sin, exp, expm1, sqrt, where, lor,
lnot, isfinite, clip, floor) and the operators + - * / % abs and comparisons, so the same function also runs
directly on numpy arrays with ``VECTOR`` (the dense model transition does). What that means
for a model's author is written at the model interface, ``services.twin.models.Model``.
"""

import math
import re
from types import SimpleNamespace

import numpy as np

Number = (int, float, bool)

SCALAR = SimpleNamespace(
    cos=math.cos,
    sin=math.sin,
    exp=math.exp,
    expm1=math.expm1,
    sqrt=math.sqrt,
    isfinite=math.isfinite,
    where=lambda c, a, b: a if c else b,
    lor=lambda a, b: a or b,
    lnot=lambda a: not a,
    clip=lambda v, lo, hi: min(max(v, lo), hi),
    floor=math.floor,
)
VECTOR = SimpleNamespace(
    cos=np.cos,
    sin=np.sin,
    exp=np.exp,
    expm1=np.expm1,
    sqrt=np.sqrt,
    isfinite=np.isfinite,
    where=np.where,
    lor=np.logical_or,
    lnot=np.logical_not,
    clip=np.clip,
    floor=np.floor,
)
_FUNCTIONS = tuple(vars(SCALAR))
_NAME = re.compile(r"\b[av]\d+\b")


class Sym:
    """A number the tape is tracing: an input or the result of a recorded line."""

    __slots__ = ("tape", "name")

    def __init__(self, tape: "Tape", name: str) -> None:
        self.tape, self.name = tape, name

    def __add__(self, other):
        return self.tape.add(self, other)

    def __radd__(self, other):
        return self.tape.add(other, self)

    def __sub__(self, other):
        return self.tape.sub(self, other)

    def __rsub__(self, other):
        return self.tape.sub(other, self)

    def __mul__(self, other):
        return self.tape.mul(self, other)

    def __rmul__(self, other):
        return self.tape.mul(other, self)

    def __truediv__(self, other):
        return self.tape.div(self, other)

    def __rtruediv__(self, other):
        return self.tape.div(other, self)

    def __mod__(self, other):
        return self.tape.binary("%", self, other)

    def __neg__(self):
        return self.tape.line("neg", self.name)

    def __abs__(self):
        return self.tape.line("abs", self.name)

    def __lt__(self, other):
        return self.tape.binary("<", self, other)

    def __le__(self, other):
        return self.tape.binary("<=", self, other)

    def __gt__(self, other):
        return self.tape.binary(">", self, other)

    def __ge__(self, other):
        return self.tape.binary(">=", self, other)

    def __bool__(self):
        raise TypeError("a traced value has no truth value: branch with xp.where")


def _ref(value) -> str:
    if isinstance(value, Sym):
        return value.name
    return repr(bool(value)) if isinstance(value, bool) else repr(float(value))


def _is(value, number: float) -> bool:
    return isinstance(value, Number) and value == number  # a constant mask (True, False) folds too


class Tape:
    """The lines traced so far; identical lines are recorded once."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str, tuple[str, ...]]] = []  # (name, operation, operands)
        self._seen: dict[tuple, Sym] = {}
        self.inputs: list[str] = []

    def input(self) -> Sym:
        name = f"a{len(self.inputs)}"
        self.inputs.append(name)
        return Sym(self, name)

    def line(self, op: str, *operands: str) -> Sym:
        key = (op, operands)
        if key not in self._seen:
            name = f"v{len(self.lines)}"
            self.lines.append((name, op, operands))
            self._seen[key] = Sym(self, name)
        return self._seen[key]

    def binary(self, op: str, a, b):
        if isinstance(a, Number) and isinstance(b, Number):
            return eval(f"{_ref(a)} {op} {_ref(b)}")  # noqa: S307 - two float literals
        return self.line(op, _ref(a), _ref(b))

    def add(self, a, b):
        if _is(a, 0.0):
            return b
        if _is(b, 0.0):
            return a
        if isinstance(a, Sym) and isinstance(b, Sym) and b.name < a.name:
            a, b = b, a  # a + b and b + a are one line
        return self.binary("+", a, b)

    def sub(self, a, b):
        if _is(b, 0.0):
            return a
        if _is(a, 0.0):
            return -b
        return self.binary("-", a, b)

    def mul(self, a, b):
        if _is(a, 0.0) or _is(b, 0.0):
            return 0.0  # a structural zero: nothing to compute
        if _is(a, 1.0):
            return b
        if _is(b, 1.0):
            return a
        if _is(a, -1.0):
            return -b
        if _is(b, -1.0):
            return -a
        if isinstance(a, Sym) and isinstance(b, Sym) and b.name < a.name:
            a, b = b, a
        return self.binary("*", a, b)

    def div(self, a, b):
        if _is(b, 1.0):
            return a
        if _is(a, 0.0):
            return 0.0
        return self.binary("/", a, b)

    def call(self, function: str, *args):
        if all(isinstance(a, Number) for a in args):
            return getattr(SCALAR, function)(*args)
        if function == "where" and isinstance(args[0], Number):
            return args[1] if args[0] else args[2]
        return self.line(function, *(_ref(a) for a in args))


class _TracingMath:
    """The ``xp`` a traced function sees: each call becomes a line."""

    def __init__(self, tape: Tape) -> None:
        for function in _FUNCTIONS:
            setattr(self, function, lambda *args, _f=function: tape.call(_f, *args))


def trace(function, n_inputs: int):
    """Run ``function(inputs, xp)`` on ``n_inputs`` symbols; returns the tape and its outputs:
    a flat sequence of symbols and constants, or a dict naming them (each a value or a list)."""
    tape = Tape()
    inputs = [tape.input() for _ in range(n_inputs)]
    outputs = function(inputs, _TracingMath(tape))
    return tape, outputs if isinstance(outputs, dict) else list(outputs)


def _layout(outputs) -> tuple[list, dict]:
    """The outputs flat, and where each named one lies in them: a slice for a list, an index
    for a single value (none for a flat sequence)."""
    if not isinstance(outputs, dict):
        return outputs, {}
    flat, layout = [], {}
    for name, value in outputs.items():
        if isinstance(value, list):
            layout[name] = slice(len(flat), len(flat) + len(value))
            flat += value
        else:
            layout[name] = len(flat)
            flat.append(value)
    return flat, layout


_BINARY = ("+", "-", "*", "/", "%", "<", "<=", ">", ">=")


def _expression(op: str, operands: tuple[str, ...]) -> str:
    if op in _BINARY:
        return f"{operands[0]} {op} {operands[1]}"
    if op == "neg":
        return f"-{operands[0]}"
    return f"{op}({', '.join(operands)})"


class Program:
    """A traced function as Python source, compiled for vectors and for scalars.

    Both return the outputs as one flat tuple; when the function returned a dict, ``outputs``
    says where each named output lies in it (``result[program.outputs["name"]]``).
    ``input_names`` (default a0, a1, ...) only label ``render``, the source for a reader."""

    def __init__(self, function, n_inputs: int, name: str = "program", input_names=None) -> None:
        tape, named = trace(function, n_inputs)
        outputs, self.outputs = _layout(named)
        refs = [_ref(o) for o in outputs]
        needed = set(_NAME.findall(" ".join(refs)))
        kept = []
        for target, op, operands in reversed(tape.lines):  # keep only what an output needs
            if target in needed:
                kept.append((target, op, operands))
                needed.update(operands)
        kept.reverse()
        self.n_lines = len(kept)
        self.name, self.input_names = name, tuple(tape.inputs if input_names is None else input_names)
        if len(self.input_names) != n_inputs:
            raise ValueError(f"{len(self.input_names)} input names for {n_inputs} inputs")
        self._inputs, self._kept, self._refs = tape.inputs, kept, refs
        head = f"def {name}({', '.join(tape.inputs)}):"
        tail = f"    return ({', '.join(refs)},)"
        plain = [f"    {target} = {_expression(op, operands)}" for target, op, operands in kept]
        self.source = "\n".join([head, *plain, tail]) + "\n"
        self.scalar = self._bind(self.source, name, SCALAR)
        self.vector = self._bind("\n".join([head, *_freeing(kept, refs), tail]) + "\n", name, VECTOR)

    def statements(self) -> tuple[tuple[str, ...], list[str], list[str]]:
        """(the inputs' names, the kept lines as ``target = expression``, the outputs'
        references): the program for another backend (services.twin.compiled)."""
        lines = [f"{target} = {_expression(op, operands)}" for target, op, operands in self._kept]
        return tuple(self._inputs), lines, list(self._refs)

    def render(self) -> str:
        """The same program for a reader: the inputs by name, and the outputs returned as a
        dict by name (when the traced function named them)."""
        named = dict(zip(self._inputs, self.input_names))

        def ref(r: str) -> str:
            return named.get(r, r)

        body = [f"    {target} = {_expression(op, tuple(map(ref, operands)))}" for target, op, operands in self._kept]
        refs = [ref(r) for r in self._refs]
        if not self.outputs:
            tail = [f"    return ({', '.join(refs)},)"]
        else:
            tail = ["    return {"]
            for name, where in self.outputs.items():
                value = f"[{', '.join(refs[where])}]" if isinstance(where, slice) else refs[where]
                tail.append(f"        {name!r}: {value},")
            tail.append("    }")
        return "\n".join([f"def {self.name}({', '.join(self.input_names)}):", *body, *tail]) + "\n"

    @staticmethod
    def _bind(source: str, name: str, xp: SimpleNamespace):
        namespace = {"__builtins__": {"abs": abs}, **vars(xp)}
        exec(compile(source, f"<{name}>", "exec"), namespace)  # noqa: S102 - source we generated from a traced function
        return namespace[name]


def _freeing(kept, refs) -> list[str]:
    """The lines with each array deleted after its last use: a step over 10 000 vessels makes
    ~800 arrays of 80 kB, and holding them all to the end (64 MB) runs every line from main
    memory instead of cache (measured: 70 us a line against 12 us)."""
    last_use: dict[str, int] = {}
    for i, (_, _, operands) in enumerate(kept):
        for used in operands:
            last_use[used] = i
    returned = set(_NAME.findall(" ".join(refs)))
    dying: dict[int, list[str]] = {}
    for used, i in last_use.items():
        if _NAME.fullmatch(used) and used not in returned:
            dying.setdefault(i, []).append(used)
    out = []
    for i, (target, op, operands) in enumerate(kept):
        out.append(f"    {target} = {_expression(op, operands)}")
        if i in dying:
            out.append(f"    del {', '.join(sorted(dying[i]))}")
    return out


# --- small matrices as nested lists of entries (symbols, arrays, floats) ---------------------
def matmul(a, b):
    return [[sum(a_ik * b[k][j] for k, a_ik in enumerate(row)) for j in range(len(b[0]))] for row in a]


def matvec(a, v):
    return [sum(a_ik * v_k for a_ik, v_k in zip(row, v)) for row in a]


def transpose(a):
    return [list(column) for column in zip(*a)]


def symmetric(size: int, entry):
    """The symmetric matrix whose upper triangle is entry(i, j): each pair computed once."""
    upper = {(i, j): entry(i, j) for i in range(size) for j in range(i, size)}
    return [[upper[min(i, j), max(i, j)] for j in range(size)] for i in range(size)]


def add(a, b):
    return [[x + y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def sub(a, b):
    return [[x - y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def cholesky(a, xp):
    """Lower L with L L' = a (a symmetric positive definite; otherwise a NaN or a raise)."""
    size = len(a)
    low = [[0.0] * size for _ in range(size)]
    for j in range(size):
        low[j][j] = xp.sqrt(a[j][j] - sum(low[j][k] * low[j][k] for k in range(j)))
        inverse = 1.0 / low[j][j]  # one division a column: a product is cheaper than a quotient
        for i in range(j + 1, size):
            low[i][j] = (a[i][j] - sum(low[i][k] * low[j][k] for k in range(j))) * inverse
    return low


def forward_solve(low, b):
    """L^-1 b for lower-triangular L and b a matrix (a list of rows)."""
    out = []
    for i, row in enumerate(b):
        inverse = 1.0 / low[i][i]  # the same line as cholesky's: traced once
        out.append([(b_ij - sum(low[i][k] * out[k][j] for k in range(i))) * inverse for j, b_ij in enumerate(row)])
    return out


def backward_solve(low, v):
    """L'^-1 v for lower-triangular L and a vector v."""
    size = len(v)
    out = [0.0] * size
    for i in reversed(range(size)):
        out[i] = (v[i] - sum(low[k][i] * out[k] for k in range(i + 1, size))) * (1.0 / low[i][i])
    return out
