"""`piploco.profiling`: the jax.profiler trace read back per op and split by named scope."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from piploco.profiling import compiled_footprint_bytes, format_report, op_names, profile, scope_of


def test_profile_splits_a_program_by_named_scope():
    """`piploco.profiling` reads the jax.profiler trace back per op: a scan's loop op is not counted
    twice, an op in the loop body runs once per iteration, and the scope doing 16x the matmul work
    takes most of the time."""

    def f(x, y):
        def body(c, _):
            with jax.named_scope("small"):
                a = jnp.tanh(c @ x[:32, :32]).sum()
            with jax.named_scope("big"):  # the sum inside: a fusion carries its root op's scope
                b = jnp.tanh(y @ y).sum()
            return c + a * 1e-9, b

        return jax.lax.scan(body, x[:32, :32], None, length=4)

    x, y = jnp.ones((256, 256)), jnp.ones((512, 512)) * 1e-3
    rep = profile(f, (x, y), repeats=2, scopes=("small", "big"))
    assert rep["num_ops_timed"] > 0 and all(o["opcode"] != "while" for o in rep["ops"])
    # The small scope's ops depend on the carry: they run once per iteration, 4 times a call.
    small = [o for o in rep["ops"] if o["scope"] == "small"]
    assert small and all(o["runs"] == 4 for o in small), small
    assert len(rep["ops"]) == rep["num_ops_timed"]  # fewer than top=25: every op is listed
    assert rep["launches_per_call"] == sum(o["runs"] for o in rep["ops"])
    assert rep["scopes"]["big"]["share"] > 0.5, rep["scopes"]
    assert abs(sum(v["share"] for v in rep["scopes"].values()) - 1) < 1e-6
    assert "big" in format_report("toy", rep)


def test_hlo_op_names_and_scopes_are_parsed():
    text = (
        '  %while.4 = (f32[2]{0}, (s32[], f32[])) while(%t), condition=%c, body=%b, metadata={op_name="jit(f)/while"}\n'
        '  ROOT %fusion.1 = f32[8]{0} fusion(%x), kind=kLoop, calls=%f, metadata={op_name="jit(g)/rollout/add"}\n'
        '  %custom-call.3 = (f32[8,8]{1,0}, s8[0]{0}) custom-call(%a, %b), custom_call_target="__cublas"'
    )
    names = op_names(text)
    assert names == {
        "while.4": ("while", "jit(f)/while"),
        "fusion.1": ("fusion", "jit(g)/rollout/add"),
        "custom-call.3": ("custom-call", ""),
    }
    scopes = ("env_step", "internal_model")
    assert scope_of("jit(f)/while/body/transpose(jvp(internal_model))/MLP/dot_general", scopes) == "internal_model"
    assert scope_of("jit(f)/env_step/vmap(physics)/add", scopes) == "env_step"
    assert scope_of("jit(f)/internal_model_x/add", scopes) == "other"


def test_compiled_footprint_counts_arguments_outputs_and_temporaries_less_donated_buffers():
    x = jnp.ones(3)  # 12 bytes in, 12 out
    assert compiled_footprint_bytes(jax.jit(lambda a: a * 2).lower(x).compile()) == 24
    # Donated: the output reuses the argument's buffer, which is counted once.
    assert compiled_footprint_bytes(jax.jit(lambda a: a * 2, donate_argnums=0).lower(x).compile()) == 12
