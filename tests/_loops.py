"""Structure of jaxprs, for tests that pin what a program's loops carry or what must not compile to a
loop (on a GPU a while loop costs its body's launches and a host sync per trip)."""


def eqns(jaxpr):
    """Every equation of a jaxpr and of the jaxprs nested in its equations' parameters."""
    for e in jaxpr.eqns:
        yield e
        for p in e.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from eqns(inner)


def rolled_loops(jaxpr) -> list:
    """Names of the loops of a jaxpr (nested ones included) that compile to a while loop: every
    while, and every scan not unrolled over its whole length."""
    return [e.primitive.name for e in eqns(jaxpr)
            if e.primitive.name == "while" or (e.primitive.name == "scan" and not (
                e.params["unroll"] is True or e.params["unroll"] >= e.params["length"]))]
