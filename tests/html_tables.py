"""Tables of our HTML pages read back with the standard library's parser (not our writer)."""

from html.parser import HTMLParser


class _Rows(HTMLParser):
    def __init__(self, table_id):
        super().__init__()
        self.table_id, self.rows, self.inside, self.cell = table_id, [], False, None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.inside = dict(attrs).get("id") == self.table_id
        elif self.inside and tag == "tr":
            self.rows.append([])
        elif self.inside and tag == "td":
            self.cell = ""

    def handle_endtag(self, tag):
        if tag == "table":
            self.inside = False
        elif self.inside and tag == "td":
            self.rows[-1].append(self.cell)
            self.cell = None

    def handle_data(self, data):
        if self.cell is not None:
            self.cell += data


def table_rows(page, table_id):
    """The rows (each a list of its cells' text) of the table `table_id` in the HTML file
    `page`, after its header row."""
    parser = _Rows(table_id)
    parser.feed(page.read_text())
    return parser.rows[1:]
