"""ReSTIR GI's equal-time settings: each form gets its own, the caller's fields win."""

from tracer import restir_gi as gi


def test_each_form_gets_its_equal_time_reuse_and_the_callers_fields_win():
    for unbiased in (True, False):
        c = gi.new_restir_gi(8, 6, 1, unbiased=unbiased).config
        assert (c.k, c.radius) == (gi.EQUAL_TIME[unbiased]["k"], gi.EQUAL_TIME[unbiased]["radius"])
        assert c.unbiased is unbiased
    assert gi.new_restir_gi(8, 6, 1).config == gi.GIConfig()  # the default form's settings
    c = gi.new_restir_gi(8, 6, 2, unbiased=False, k=2, m_clamp=7.0).config
    assert (c.k, c.radius, c.m_clamp) == (2, gi.EQUAL_TIME[False]["radius"], 7.0)
