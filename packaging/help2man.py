#!/usr/bin/env python3
"""A man page from a program's --help (as help2man does, without its Perl): NAME, SYNOPSIS and the
--help text verbatim.  packaging/help2man.py BINARY VERSION > page.1"""
import os
import subprocess
import sys


def esc(line: str) -> str:
    line = line.replace("\\", "\\e")
    return ("\\&" + line) if line.startswith((".", "'")) else line


def main() -> int:
    binary, version = sys.argv[1], sys.argv[2]
    name = os.path.basename(binary)
    text = subprocess.run([binary, "--help"], capture_output=True, text=True, timeout=30).stdout
    if not text.strip():
        print(f"help2man.py: {binary} --help printed nothing", file=sys.stderr)
        return 1
    lines = text.rstrip("\n").splitlines()
    summary = {"beamcald": "HDL-64E S2 correction daemon: packets in, corrected points out",
               "beamcal-correct": "correct a pcap capture with a calibration table",
               "beamcal-replay": "send the sensor packets of a capture over UDP",
               "beamcal-bench": "correction kernel and daemon pipeline benchmarks",
               "beamcal-can-dump": "print or send the CAN status frames of the C encoder"}.get(name, name)
    out = [f'.TH {name.upper()} 1 "" "beamcal {version}" "beamcal"', ".SH NAME", f"{name} \\- {summary}",
           ".SH SYNOPSIS", ".nf"]
    usage = [ln for ln in lines if ln.startswith(("usage:", "       ", "         ")) or ln.lstrip().startswith("[")]
    out += [esc(ln.replace("usage: ", "", 1)) for ln in usage[:12]] or [name]
    out += [".fi", ".SH DESCRIPTION", ".nf"] + [esc(ln) for ln in lines] + [".fi",
            ".SH SEE ALSO", "beamcald(1), beamcal-correct(1), beamcal-replay(1), beamcal-bench(1), beamcal-can-dump(1);",
            "/usr/share/doc/beamcal/"]
    sys.stdout.write("\n".join(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
