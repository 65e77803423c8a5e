"""Crawler3 domain: the crawler with a three-link arm (``crawler_mjcf.build(n_links=3)``).

The same task as :mod:`tasks.crawler` (reward = forward displacement per 0.2 s step), with three
servos: observation o ∈ [0, 1]³, action u ∈ [0, 1]³, and the sigmoid perceptron of the paper on
s = [o₁, o₂, o₃, 1] (n = 12 parameters). Its hyper-parameters are the two-link crawler's, not
re-tuned. This module is all a new task needs: the model, two factories, one ``register`` call.
"""

from __future__ import annotations

import functools
import math
import os

import mujoco as mj

import tasks
from crawler_mjcf import build
from tasks import crawler

N_LINKS = 3


@functools.cache
def _default_xml() -> str:
    return build(n_links=N_LINKS)


def load_model(model: str | os.PathLike | mj.MjModel | None = None,
               control_period: float = crawler.CONTROL_PERIOD) -> mj.MjModel:
    """The three-link model for None, else the crawler MJCF file (or compiled model) ``model``."""
    if model is None:
        return crawler.compile_xml(_default_xml(), f"built with n_links={N_LINKS}")
    return crawler.load_model(model, control_period)


def forward(time_limit: float = math.inf, random=None, model=None, sensor_noise: float = 0.0,
            control_period: float = crawler.CONTROL_PERIOD, observation: str = "joints",
            environment_kwargs: dict | None = None):
    """The three-link crawler's ``forward`` task as a dm_control Environment (arguments: ``crawler.forward``)."""
    return crawler.forward(time_limit=time_limit, random=random, model=load_model(model, control_period),
                           sensor_noise=sensor_noise, control_period=control_period, observation=observation,
                           environment_kwargs=environment_kwargs)


def trials(rngs, model=None, sensor_noise: float = 0.0, time_limit: float = math.inf,
           control_period: float = crawler.CONTROL_PERIOD, observation: str = "joints") -> crawler.CrawlerTrials:
    """K batched three-link crawlers (``crawler.CrawlerTrials``)."""
    return crawler.CrawlerTrials(rngs, model=load_model(model, control_period), sensor_noise=sensor_noise,
                                 time_limit=time_limit, control_period=control_period, observation=observation)


#: Reward per step of the best sigmoid-perceptron controller found by CMA-ES (tools/crawler_optimum.py
#: --task crawler3, docs/results/crawler3_optimum.json): 0.0745 m/step = 0.37 m/s over 2000 steps. Two
#: searches of 12 000 evaluations (seeds 0 and 1) found different weights within 0.4 % of each other
#: (0.0742 and 0.0745); the better is the reference, a lower bound on the controller class's optimum.
EMPIRICAL_OPTIMUM = 0.07449691987852655

#: The crawler's hyper-parameters, but NPG(u) with the paper's eq. (3) and no trust region: the crawler's
#: forgetting Fisher (κ = 0.01) was not better here (seed 7, 8 trials × 30 000 steps: final 0.0505 ± 0.0053
#: against 0.0562 ± 0.0058 with κ = 0; docs/FALLS.md), and its trust region was measured with κ = 0.01 only
LEARNER_DEFAULTS = {**crawler.LEARNER_DEFAULTS,
                    "npg-u": {**crawler.LEARNER_DEFAULTS["npg-u"], "fisher_rate": 0.0, "trust_kl": 0.0}}

SPEC = tasks.register("crawler3", crawler.task_spec(
    forward, trials, N_LINKS, LEARNER_DEFAULTS, {"empirical_optimum": EMPIRICAL_OPTIMUM},
    "the crawler with a three-link arm (12 controller parameters); hyper-parameters not re-tuned",
    "Crawler3-v0"))
