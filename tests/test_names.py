"""One name per thing: the methods apart from their libraries, the old names still read, one set of defaults."""

from __future__ import annotations

import dataclasses
import inspect
import json
import subprocess
import sys
import typing
import warnings

import pytest
from conftest import BASE_SCENARIO

import vtol_mj
from vtol_mj.control import registry
from vtol_mj.control.nmpc import Nmpc
from vtol_mj.control.options import NLP_SOLVER, NLP_SOLVERS, QP_SOLVERS, RENAMED, FastPath, Method
from vtol_mj.control.qp import QP_CLASSES
from vtol_mj.control.rti import RtiMpc
from vtol_mj.io.channels import PACKAGES
from vtol_mj.model.problem import MpcSettings
from vtol_mj.sim.scenario import Controller, from_dict, load_scenario

PAPER = "paper"


@pytest.mark.parametrize("old, new", [("osqp", "rti"), ("ipopt", "qcqp")])
def test_an_old_method_name_is_read_as_the_new_with_one_note(old, new):
    with pytest.warns(FutureWarning, match=f'controller.solver = "{old}" is read as "{new}"') as caught:
        sc = from_dict({**BASE_SCENARIO, "controller": {"solver": old}})
    assert sc.controller.solver == new and len(caught) == 1
    with warnings.catch_warnings():  # the new name: no note
        warnings.simplefilter("error")
        assert from_dict({**BASE_SCENARIO, "controller": {"solver": new}}).controller.solver == new


def test_the_cli_prints_the_note_as_one_line_and_flies(tmp_path):
    """In its own process, as a user runs it (pytest records warnings instead of printing them)."""
    args = ["run", PAPER, "--solver", "osqp", "--duration", "0.2", "--no-rrd", "--out", str(tmp_path / "r")]
    done = subprocess.run([sys.executable, "-m", "vtol_mj", *args], capture_output=True, text=True, timeout=300)
    notes = [line for line in done.stderr.splitlines() if line.startswith("vtol-mj: note:")]
    assert done.returncode in (0, 1) and len(notes) == 1, done.stderr
    assert '"osqp" is read as "rti"' in notes[0] and "Warning" not in done.stderr, done.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert (summary["solver"], summary["qp_solver"], summary["nlp_solver"]) == ("rti", "daqp", None)


@pytest.mark.parametrize(
    "overrides, libraries",
    [({}, ("daqp", None)), ({"qp_solver": "osqp"}, ("osqp", None)), ({"solver": "qcqp"}, (None, "ipopt")),
     ({"solver": "cbf-qp"}, ("osqp", None)), ({"solver": "nmpc"}, (None, "fatrop")),
     ({"solver": "nmpc", "nlp_solver": "ipopt"}, (None, "ipopt"))],
)  # fmt: skip
def test_the_summary_names_the_libraries_that_flew(overrides, libraries):
    s = vtol_mj.run(load_scenario(PAPER), duration=0.1, **overrides).summary
    assert (s.qp_solver, s.nlp_solver) == libraries


def test_the_exact_fallback_names_ipopt_beside_the_qp_library():
    sc = from_dict({**BASE_SCENARIO, "controller": {"exact_fallback": True}})
    assert sc.controller.libraries() == ("daqp", "ipopt")


def test_a_log_records_every_solver_library():
    assert {"osqp", "daqp", "casadi"} <= set(PACKAGES)


def test_one_set_of_defaults():
    """The scenario's controller section, the MPC settings, the fast path and the backends' own defaults agree."""
    section, settings = Controller(), MpcSettings()
    for f in dataclasses.fields(MpcSettings):
        if f.name not in ("snap_max", "yaw_acc_max", "acc_max"):  # derived from the vehicle where not given
            assert getattr(section, f.name) == getattr(settings, f.name), f.name
    assert section.fast_path() == FastPath() and section.nlp_solver == NLP_SOLVER
    assert section.solver == Method.RTI
    assert inspect.signature(Nmpc).parameters["nlp_solver"].default == NLP_SOLVER
    mpc = RtiMpc(vtol_mj.build(load_scenario(PAPER)).problem)
    assert mpc.options == FastPath() and mpc.scp_max_iter == FastPath().scp_iterations


def test_the_choices_are_the_libraries_of_the_options():
    fields = Controller.model_fields
    assert set(typing.get_args(fields["qp_solver"].annotation)) == set(QP_SOLVERS)
    assert set(typing.get_args(fields["nlp_solver"].annotation)) == set(NLP_SOLVERS)
    assert set(QP_CLASSES) == set(QP_SOLVERS)
    assert set(registry.BUILTIN) == set(Method) and not set(RENAMED) & set(registry.BUILTIN)
