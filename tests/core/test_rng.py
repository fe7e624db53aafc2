import numpy as np
import torch

from drake_mfc.core import rng

G, M1, M2 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def mix_ref(z):
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * M1
        z = (z ^ (z >> np.uint64(27))) * M2
        return z ^ (z >> np.uint64(31))


def uniform_ref(seed, stream, step, n):
    with np.errstate(over="ignore"):
        k = mix_ref(np.uint64(seed) + G)
        k = mix_ref(k ^ (np.uint64(stream) * G))
        k = mix_ref(k + np.uint64(step) * G)
        j = np.arange(1, n + 1, dtype=np.uint64)
        return (mix_ref(k + j * G) >> np.uint64(11)).astype(np.float64) * 2.0 ** -53


def test_torch_int64_hash_matches_uint64_reference_bit_for_bit():
    seeds = rng.as_seeds([0, 1, 12345, 2**40 + 7])
    for stream, step in [(1, 0), (3, 17), (10, 999)]:
        u = rng.uniform(seeds, stream, step, (50,))
        torch_path = rng.uniform_from_bits(rng.bits(rng.keys(seeds, stream, step), 50))
        for b, s in enumerate(seeds.tolist()):
            ref = uniform_ref(s, stream, step, 50)
            assert np.array_equal(u[b].numpy(), ref)
            assert np.array_equal(torch_path[b].numpy(), ref)


def test_streams_and_steps_differ_and_repeat():
    s = rng.as_seeds([5])
    a = rng.uniform(s, rng.Stream.MOVE, 3, (100,))
    assert torch.equal(a, rng.uniform(s, rng.Stream.MOVE, 3, (100,)))
    assert not torch.equal(a, rng.uniform(s, rng.Stream.MOVE, 4, (100,)))
    assert not torch.equal(a, rng.uniform(s, rng.Stream.NOISE, 3, (100,)))


def test_batch_member_equals_alone():
    many = rng.normal(rng.as_seeds([7, 8, 9]), rng.Stream.MOVE, 2, (30, 2))
    alone = rng.normal(rng.as_seeds([8]), rng.Stream.MOVE, 2, (30, 2))
    assert torch.equal(many[1], alone[0])


def test_normal_and_poisson_moments():
    z = rng.normal(rng.as_seeds(range(200)), 3, 0, (500,))
    assert abs(float(z.mean())) < 0.01 and abs(float(z.std()) - 1) < 0.01
    u = rng.uniform(rng.as_seeds(range(20000)), 6, 0, (1,))[:, 0]
    p = rng.poisson(u, 0.4).double()
    assert abs(float(p.mean()) - 0.4) < 0.02 and abs(float(p.var()) - 0.4) < 0.03
    # inversion: u below P(0) = exp(-0.4) gives 0
    assert int(rng.poisson(torch.tensor([0.5]), 0.4)) == 0
    assert int(rng.poisson(torch.tensor([0.7]), 0.4)) == 1


def test_ndtri_kernel_and_torch_match_scipy():
    from scipy.special import ndtri as scipy_ndtri
    p = np.concatenate([np.random.default_rng(0).uniform(size=20000), np.logspace(-300, -1, 500),
                        1 - np.logspace(-16, -1, 500)])
    ref = scipy_ndtri(p)
    got = rng.ndtri(torch.tensor(p)).numpy()
    assert np.max(np.abs(got - ref) / np.maximum(1, np.abs(ref))) < 1e-14
    seeds = rng.as_seeds([3, 4])
    z = rng.normal(seeds, rng.Stream.MOVE, 2, (300,))            # CPU kernel
    k = rng.keys(seeds, rng.Stream.MOVE, 2)
    u = rng.open_uniform_from_bits(rng.bits(k, 300))
    assert torch.allclose(z, rng.ndtri(u), rtol=0, atol=1e-14)


def test_key_kernel_matches_torch_reference():
    seeds = rng.as_seeds([0, 1, -7, 2**62])
    for stream, step in [(1, 0), (9, 123456), (3, torch.tensor([0, 1, 2, 3]))]:
        st = torch.as_tensor(step, dtype=torch.int64)
        assert torch.equal(rng.keys(seeds, stream, step), rng.keys_reference(seeds, stream, st))
