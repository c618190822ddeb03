"""emcee is imported without scipy (its KDE move only), and still samples; the tape
stage imports no scipy."""

import subprocess
import sys

import numpy as np


def test_the_posterior_modules_do_not_import_scipy_stats():
    code = ("import sys, measure.mapping.posterior, measure.mapping.points;"
            "print('scipy.stats' in sys.modules, 'emcee' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "True"]


def test_the_tape_stage_imports_no_scipy_at_all():
    """A tape session's mapping modules (edges, geometry, the posterior with its indexing,
    start and step fit) leave no scipy module loaded, nor tqdm (issue 14: import cost)."""
    code = ("import sys, measure.mapping.posterior, measure.mapping.edges,"
            " measure.mapping.geometry, measure.mapping.lateral;"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'tqdm')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_scipy_stats_imports_as_usual_afterwards():
    code = ("from measure.mapping._emcee import emcee; import scipy.stats;"
            "print(round(float(scipy.stats.norm.cdf(1.0)), 4))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "0.8413"


def test_emcee_so_imported_samples_a_gaussian():
    from measure.mapping._emcee import emcee

    rng = np.random.default_rng(1)
    sampler = emcee.EnsembleSampler(16, 2, lambda x: -0.5 * np.sum(x * x, axis=1),
                                    vectorize=True, moves=[(emcee.moves.DEMove(), 1.0)])
    # emcee draws its moves from a legacy RandomState of its own: seed it for a fixed run
    sampler.random_state = np.random.RandomState(1).get_state()
    sampler.run_mcmc(rng.normal(size=(16, 2)), 1500, progress=False)
    draws = sampler.get_chain(discard=300, flat=True)
    assert abs(draws.mean()) < 0.1
    assert abs(draws.std() - 1.0) < 0.1
