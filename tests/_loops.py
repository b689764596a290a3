"""Loop structure of jaxprs, for tests that pin what must not compile to a loop (on a GPU a while loop
costs its body's launches and a host sync per trip)."""


def rolled_loops(jaxpr) -> list:
    """Names of the loops of a jaxpr (nested ones included) that compile to a while loop: every
    while, and every scan not unrolled over its whole length."""
    out = []
    for e in jaxpr.eqns:
        p = e.params
        if e.primitive.name == "while" or (e.primitive.name == "scan"
                                           and not (p["unroll"] is True or p["unroll"] >= p["length"])):
            out.append(e.primitive.name)
        for v in p.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    out += rolled_loops(inner)
    return out
