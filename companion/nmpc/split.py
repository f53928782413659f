"""A stage function split at its costate: the part that does not depend on it, then the part that does.

The backward recursion of a rollout evaluates ``H_x, H_u`` at stage i once lambda_{i+1} is known,
after the forward recursion has evaluated ``f`` at the same (x_i, v_i). Most of ``H_x, H_u`` does not
depend on lambda (the cost's gradient, the tanh of the rate penalty, the partial derivatives of
``f``'s operations), so evaluated in the backward pass it repeats work the forward pass could have
done. :func:`split_at` cuts a function's algorithm in two:

- ``forward(x, v, p) -> (f, aux)``: the stage's ``f`` and every value independent of lambda that the
  rest needs (``aux``), in one function, so casadi's common-subexpression elimination shares their
  work;
- ``backward(aux, x, v, lmd, p) -> outputs``: only the operations that depend on lambda, the rest read
  from ``aux``.

The backward's operations are the original function's, in its order, on the same operands, so it
gives the same values.
"""

from __future__ import annotations

import casadi as ca

__all__ = ["split_at"]

_UNARY = {ca.OP_SQ: lambda a: a * a, ca.OP_TWICE: lambda a: 2 * a, ca.OP_NEG: lambda a: -a, ca.OP_TANH: ca.tanh,
          ca.OP_SQRT: ca.sqrt, ca.OP_SIN: ca.sin, ca.OP_COS: ca.cos, ca.OP_EXP: ca.exp, ca.OP_FABS: ca.fabs,
          ca.OP_INV: lambda a: 1 / a}
_BINARY = {ca.OP_ADD: lambda a, b: a + b, ca.OP_SUB: lambda a, b: a - b, ca.OP_MUL: lambda a, b: a * b,
           ca.OP_DIV: lambda a, b: a / b, ca.OP_FMAX: ca.fmax, ca.OP_FMIN: ca.fmin, ca.OP_LE: lambda a, b: a <= b,
           ca.OP_LT: lambda a, b: a < b, ca.OP_IF_ELSE_ZERO: lambda c, a: ca.if_else(c, a, 0)}  # fmax and its derivative (the motor lag)
_OPERATION_NAMES = {getattr(ca, name): name[3:].lower() for name in dir(ca) if name.startswith("OP_")}


def split_at(fn: ca.Function, costate: int, forward_outputs: list[ca.SX], inputs: list[ca.SX], name: str):
    """``fn`` (SX, inputs ``inputs``, its input ``costate`` the costate) split into (forward, backward,
    aux size). ``forward_outputs``: the expressions in ``inputs`` (without the costate) that the
    forward function returns before ``aux``.

    Raises:
        ValueError: an operation this split does not know (the message names it).
    """
    n = fn.n_instructions()
    value: dict[int, tuple] = {}  # work slot -> (expression in inputs or None, depends on the costate, node id)
    aux_exprs: list[ca.SX] = []
    aux_of_node: dict[int, int] = {}  # node id -> index in aux
    aux_sym = ca.SX.sym("aux", n)  # at most one per operation; the used ones are kept
    back: dict[int, ca.SX] = {}  # node id -> its expression in (aux, inputs) for the backward
    outputs: list[list] = [[None] * fn.nnz_out(i) for i in range(fn.n_out())]

    def operand(slot):
        expr, dependent, node = value[slot]
        if dependent or expr.is_constant() or expr.is_symbolic():  # the function's symbols are its inputs
            return back.get(node, expr)
        if node not in aux_of_node:
            aux_of_node[node] = len(aux_exprs)
            aux_exprs.append(expr)
        return aux_sym[aux_of_node[node]]

    for k in range(n):
        op, ins, outs = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_INPUT:
            value[outs[0]] = (inputs[ins[0]][ins[1]], ins[0] == costate, k)
        elif op == ca.OP_CONST:
            value[outs[0]] = (ca.SX(fn.instruction_constant(k)), False, k)
        elif op == ca.OP_OUTPUT:
            outputs[outs[0]][outs[1]] = operand(ins[0])
        elif op in _UNARY or op in _BINARY:
            table, arity = (_UNARY, 1) if op in _UNARY else (_BINARY, 2)
            slots = ins[:arity]
            dependent = any(value[s][1] for s in slots)
            if dependent:  # in the backward alone: no expression in the inputs is needed
                back[k] = table[op](*[operand(s) for s in slots])
            value[outs[0]] = (None if dependent else table[op](*[value[s][0] for s in slots]), dependent, k)
        else:
            raise ValueError(f"split_at({fn.name()}): operation {_OPERATION_NAMES.get(op, op)} at instruction {k} is not supported")
    aux = ca.vertcat(*aux_exprs) if aux_exprs else ca.SX(0, 1)
    used = aux_sym[: len(aux_exprs)]
    forward_inputs = [s for i, s in enumerate(inputs) if i != costate]
    forward = ca.Function(f"{name}_forward", forward_inputs, [*forward_outputs, aux], {"cse": True})
    backward = ca.Function(
        f"{name}_backward", [used, *inputs], [ca.vertcat(*column) for column in outputs], {"cse": True})
    return forward, backward, len(aux_exprs)
