"""The backend's lighter Taichi frontend: errors still say where, and debug restores Taichi's."""

import inspect

import pytest


def _broken_kernel():
    import taichi as ti

    @ti.func
    def uses_an_undefined_name(i: ti.i32) -> ti.i32:
        return i + undefined_in_this_module      # noqa: F821  (the error under test)

    @ti.kernel
    def broken() -> ti.i32:
        return uses_an_undefined_name(1)

    src, first = inspect.getsourcelines(_broken_kernel)
    line = first + next(k for k, t in enumerate(src) if "return i + undefined" in t)
    return broken, line


def test_a_kernel_error_still_names_its_file_line_and_function(backend):
    import taichi as ti

    from taichi_swarm.backend import _short_source_position
    from taichi.lang.ast import ast_transformer_utils

    assert ast_transformer_utils.ASTTransformerContext.get_pos_info is _short_source_position
    broken, line = _broken_kernel()
    with pytest.raises(ti.TaichiCompilationError) as err:
        broken()
    msg = str(err.value)
    assert f'{__file__}", line {line}, in uses_an_undefined_name' in msg
    assert "undefined_in_this_module" in msg


def _twice_kernel():
    import taichi as ti

    @ti.func
    def plus_one(i: ti.i32) -> ti.i32:
        return i + 1

    @ti.kernel
    def twice() -> ti.i32:
        return plus_one(plus_one(1))

    return twice


def test_the_lighter_frontend_reads_a_source_once(backend):
    from taichi.lang import kernel_impl

    before = kernel_impl.getsourcelines.cache_info()
    assert _twice_kernel()() == 3
    after = kernel_impl.getsourcelines.cache_info()
    assert after.misses - before.misses == 2          # the kernel and its ti.func, once each
    assert after.hits - before.hits >= 1               # the ti.func's second call site


def test_debug_mode_restores_taichis_frontend_and_leaving_it_lightens_it_again():
    from taichi.lang import kernel_impl
    from taichi.lang.ast import ast_transformer_utils

    from taichi_swarm.backend import _short_source_position, init_backend

    ctx = ast_transformer_utils.ASTTransformerContext
    try:
        init_backend("cpu", precision="f32", debug=True)
        assert ctx.get_pos_info is not _short_source_position
        assert not hasattr(kernel_impl.getsourcelines, "cache_info")
        broken, _ = _broken_kernel()        # Taichi's own message: the excerpt, a caret
        with pytest.raises(Exception) as err:
            broken()
        assert "^" in str(err.value)
    finally:
        init_backend("cpu", precision="f32")             # the suite's backend
    assert ctx.get_pos_info is _short_source_position
    assert hasattr(kernel_impl.getsourcelines, "cache_info")
