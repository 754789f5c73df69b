"""CasADi SX functions as plain data: the acados peer's copy of the NMPC's dynamics.

pip's CasADi writes serialisations (`Function.serialize`) that the CasADi vendored in the acados wheel
cannot read, so the driver (`acados_compare`) sends the algorithm of an SX function instead: its
instructions as named operations and numbers (`encode_sx_function`), which any CasADi version rebuilds
(`decode_sx_function`). The peer (`acados_peer.py`, a script under the acados interpreter) imports this
module from its own folder; it imports nothing but CasADi, and CasADi only inside the functions.
"""

from __future__ import annotations

from typing import Any

__all__ = ["decode_sx_function", "encode_sx_function"]

_UNARY = {
    "OP_ASSIGN": lambda a: a,
    "OP_NEG": lambda a: -a,
    "OP_TWICE": lambda a: 2 * a,
    "OP_SQ": lambda a: a * a,
    "OP_INV": lambda a: 1 / a,
}
_UNARY_NAMED = ("exp", "log", "sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh")
_BINARY = {
    "OP_ADD": lambda a, b: a + b,
    "OP_SUB": lambda a, b: a - b,
    "OP_MUL": lambda a, b: a * b,
    "OP_DIV": lambda a, b: a / b,
    "OP_POW": lambda a, b: a**b,
    "OP_CONSTPOW": lambda a, b: a**b,
}


def encode_sx_function(fun: Any) -> dict[str, Any]:
    """The algorithm of a CasADi SX function as plain data, readable by any CasADi version.

    Args:
        fun: A `casadi.Function` of SX type with dense vector inputs and outputs.

    Returns:
        `name`, `inputs` and `outputs` (names and sizes), `work` (the work vector's size) and
        `instructions`: one `[operation name, inputs, outputs, constant]` per instruction, the operation
        named as CasADi's `OP_*` constant (`OP_INPUT`: inputs `[input, nonzero]`; `OP_OUTPUT`: outputs
        `[output, nonzero]`; otherwise work indices).

    Raises:
        ValueError: If `fun` is not an SX function, has a sparse input or output, or uses an operation
            `decode_sx_function` does not rebuild.
    """
    import casadi as ca

    if not fun.is_a("SXFunction"):
        raise ValueError(f"encode_sx_function needs an SX function, got {fun.class_name()} {fun.name()}")
    sides = (("input", fun.n_in(), fun.sparsity_in), ("output", fun.n_out(), fun.sparsity_out))
    for kind, count, sparsity in sides:
        for i in range(count):
            if not (sparsity(i).is_dense() and sparsity(i).is_column()):
                shape = sparsity(i).dim()
                raise ValueError(f"{kind} {i} of {fun.name()} must be a dense column, got {shape}")
    names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
    known = {"OP_INPUT", "OP_OUTPUT", "OP_CONST", *_UNARY, *_BINARY}
    known |= {f"OP_{n.upper()}" for n in _UNARY_NAMED}
    instructions = []
    for k in range(fun.n_instructions()):
        name = names[fun.instruction_id(k)]
        if name not in known:
            raise ValueError(
                f"{fun.name()} uses {name}, which the acados peer cannot rebuild (known: {sorted(known)})"
            )
        constant = float(fun.instruction_constant(k)) if name == "OP_CONST" else None
        instructions.append([name, list(fun.instruction_input(k)), list(fun.instruction_output(k)), constant])
    return {
        "name": fun.name(),
        "inputs": [[fun.name_in(i), fun.numel_in(i)] for i in range(fun.n_in())],
        "outputs": [[fun.name_out(i), fun.numel_out(i)] for i in range(fun.n_out())],
        "work": int(fun.sz_w()),
        "instructions": instructions,
    }


def decode_sx_function(data: dict[str, Any]) -> Any:
    """Rebuild the SX function of `encode_sx_function` with the CasADi of this interpreter."""
    import casadi as ca

    inputs = [ca.SX.sym(name, size) for name, size in data["inputs"]]
    outputs: list[list[Any]] = [[ca.SX(0)] * size for _, size in data["outputs"]]
    work: list[Any] = [None] * data["work"]
    for name, args, results, constant in data["instructions"]:
        if name == "OP_INPUT":
            work[results[0]] = inputs[args[0]][args[1]]
        elif name == "OP_OUTPUT":
            outputs[results[0]][results[1]] = work[args[0]]
        elif name == "OP_CONST":
            work[results[0]] = ca.SX(constant)
        elif name in _BINARY:
            work[results[0]] = _BINARY[name](work[args[0]], work[args[1]])
        elif name in _UNARY:
            work[results[0]] = _UNARY[name](work[args[0]])
        else:
            work[results[0]] = getattr(ca, name[3:].lower())(work[args[0]])
    return ca.Function(
        data["name"],
        inputs,
        [ca.vertcat(*column) for column in outputs],
        [name for name, _ in data["inputs"]],
        [name for name, _ in data["outputs"]],
    )
