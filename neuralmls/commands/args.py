"""What the verbs share: the parser class, argument types, the common arguments and flags,
the scene options built from the formats' declarations, and the verb's rig."""

import argparse

from neuralmls.runtime.errors import UsageError
from neuralmls.runtime.rig_format import MLS_MODES

from neuralmls import service


class Parser(argparse.ArgumentParser):
    """argparse with the one error form of every verb: ``neuralmls: error: <verb>:
    <problem> (see 'neuralmls <verb> --help')`` (the verb is left out for the top level)."""

    def error(self, message):
        verb = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        self.exit(2, f"neuralmls: error: {verb + ': ' if verb else ''}{message} "
                     f"(see '{self.prog} --help')\n")


# ------------------------------------------------------------------ argument types
def temperature(text):
    """A temperature in the documented range (see ``neuralmls.runtime.rig.check_temperature``)."""
    from neuralmls.runtime.rig import check_temperature
    try:
        return check_temperature(text)
    except UsageError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def temperature_list(text):
    return [temperature(t) for t in text.split(",") if t.strip()]


def whole_number(low, high=None, noun="an integer", bounds=None):
    """An argparse type: an int in [low, high] (no upper bound when ``high`` is None);
    ``noun`` names what the text is not, ``bounds`` words the range in the error."""
    bounds = bounds or (f">= {low}" if high is None else f"between {low} and {high}")

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {noun}: {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be {bounds}, got {value}")
        return value
    return parse


positive_int = whole_number(1)


def modes(text):
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = sorted(set(names) - set(MLS_MODES))
    if bad or not names:
        raise argparse.ArgumentTypeError(f"modes are {', '.join(MLS_MODES)}, got {text!r}")
    return tuple(m for m in MLS_MODES if m in names)


# ------------------------------------------------------------------ common arguments
ASSETS = "OBJ, PLY, XYZ, STL, OFF, USD or glTF"  # the formats, as the verbs' help names them


def rig(p):
    """The positional ``rig`` of a verb that reads a rig written by ``train``."""
    p.add_argument("rig", help="rig file written by 'neuralmls train'")


def rest_asset(p):
    """The positional ``asset`` of a verb that deforms an asset: its rest pose."""
    p.add_argument("asset", help=f"{ASSETS} asset (rest pose)")


def deformation(p, text=None):
    """``--deformation/-d JSON[:NAME]``: a deformation file and one of its deformations
    (see :func:`spec_file`); ``text`` is its help for this verb."""
    p.add_argument("--deformation", "-d", default=None, metavar="JSON[:NAME]", help=text)


# ------------------------------------------------------------------ common flags
def common(p, run):
    """The flags every verb but ``inspect`` takes (-q, --json), and ``run`` as the verb's
    handler; returns ``p``."""
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or info lines")
    p.add_argument("--json", action="store_true",
                   help="print one JSON document on stdout (implies --quiet)")
    p.set_defaults(func=run)
    return p


def expect_sha256(p):
    p.add_argument("--expect-sha256", default=None, metavar="HEX",
                   help="refuse the rig unless its digest (shown by 'inspect') or the sha256 "
                        "of the .rig file equals HEX, a value you trust (see README: threat "
                        "model)")


# ------------------------------------------------------------------ format options
METAVARS = {"prim": "PATTERN"}  # how --help names an option's value, where not by choices
TITLES = {"usd": "USD", "gltf": "glTF"}  # how --help names a format (default: upper case)


def add_format_options(p, verb):
    """``--<key>`` for every option the formats declare for ``verb``; its help says which
    formats take it ("scenes (USD, glTF) only: ...")."""
    from neuralmls.runtime.formats import declared_options, formats_taking
    for option in declared_options(verb):
        flag = "--" + option.key
        takers = ", ".join(TITLES.get(n, n.upper()) for n in formats_taking(option.key))
        text = f"scenes ({takers}) only: {option.help}"
        if option.kind == "multi":
            p.add_argument(flag, action="append", default=None, help=text,
                           choices=option.choices or None, metavar=METAVARS.get(option.key))
        elif option.kind == "choice":
            p.add_argument(flag, choices=option.choices, default=option.default, help=text)
        else:
            p.add_argument(flag, action="store_true", help=text)


def format_options(args, verb, path):
    """The AssetOptions the verb was given for the asset ``path``, checked against its
    format (:func:`neuralmls.runtime.formats.check_options`); UsageError naming the flags
    its format does not take and the formats that do."""
    from neuralmls.runtime.formats import (AssetOptions, check_options, declared_options,
                                           format_for, formats_taking)
    declared = declared_options(verb)
    values = {}
    for option in declared:
        value = getattr(args, option.key)
        if option.kind == "multi":
            value = tuple(value) if value else None
        elif option.kind == "flag":
            value = bool(value)
        values[option.field] = value
    options = AssetOptions(**values)
    given = options.given()
    if not given:
        return options
    fmt = format_for(path)
    try:
        check_options(fmt, options)
    except UsageError:
        refused = [o for o in declared if o.field in given and o not in fmt.declares]
        if not refused:
            raise
        takers = list(dict.fromkeys(n for o in refused for n in formats_taking(o.key)))
        raise UsageError(f"{path}: {', '.join('--' + o.key for o in refused)} cannot be "
                         f"used with {fmt.name} files (only {', '.join(takers)})") from None
    return options


# ------------------------------------------------------------------ the verb's rig
def load_rig(args, console=None, cache=None):
    """The verb's rig with its --cache-dir, --engine and --expect-sha256; format notes
    are printed as warnings."""
    return service.load_rig(args.rig, cache_dir=getattr(args, "cache_dir", None),
                            engine=getattr(args, "engine", "auto"),
                            expect_sha256=getattr(args, "expect_sha256", None), cache=cache,
                            warn=console.warn if console is not None else None)


def cache_warnings(rig, console):
    if rig.cache is not None and hasattr(rig.cache, "take_warnings"):
        for w in rig.cache.take_warnings():
            console.warn(w)


def spec_file(spec):
    """The file of a ``JSON[:NAME]`` deformation argument."""
    if spec is None:
        return None
    from neuralmls.runtime.control_points import split_deformation_spec
    return split_deformation_spec(spec)[0]
